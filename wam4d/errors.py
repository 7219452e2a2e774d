"""User-facing errors: bad input that the user can fix (the message says how)."""


class Wam4dError(RuntimeError):
    """Bad input or state; the message names the file/episode/field and the fix."""
