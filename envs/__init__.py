"""Simulated environments the collect and eval stages share (Meta-World)."""
