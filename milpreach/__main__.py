"""``python -m milpreach``: the same command-line interface as the ``milpreach`` script."""

from milpreach.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
