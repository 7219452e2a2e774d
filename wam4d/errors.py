"""User-facing errors: bad input that the user can fix (the message says how).

A message starts with what is at fault -- a path, a configuration key
(``train.cache: ...``), ``episode 3: ...`` -- and ends with the fix. It never names
its stage or says "error": the command line prints it as
``wam4d <command>: error: <message>`` (see ``cli/commands.py``).
"""


class Wam4dError(RuntimeError):
    """Bad input or state; the message names the file/episode/field and the fix."""
