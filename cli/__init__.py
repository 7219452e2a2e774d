"""The top layer: the ``wam4d`` command line, ``wam4d run`` and its report."""

from wam4d.cli.commands import main

__all__ = ["main"]
