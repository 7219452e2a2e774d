"""Session fixtures of the extract stage."""
