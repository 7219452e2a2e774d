"""``python -m wam4d.cli`` (for torchrun): the ``wam4d`` command."""

from wam4d.cli.commands import main

if __name__ == "__main__":
    raise SystemExit(main())
