"""Session fixtures of the collect stage."""
