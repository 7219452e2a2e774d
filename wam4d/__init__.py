"""wam4d: offline 4D teacher-feature caching, training and evaluation for 4D-WAM."""

__version__ = "0.1.0"
