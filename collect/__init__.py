"""The collect stage: scripted demonstrations recorded as LeRobot datasets."""
