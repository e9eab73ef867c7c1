"""``python -m tokenadapt`` (and ``torchrun -m tokenadapt``) runs the CLI."""

from tokenadapt.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
