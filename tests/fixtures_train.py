"""Session fixtures of the train stage."""
