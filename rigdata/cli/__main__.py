"""``python -m rigdata.cli ...``: the same as the ``rigdata`` command."""

from rigdata.cli import main

if __name__ == "__main__":  # pragma: no cover
    main()
