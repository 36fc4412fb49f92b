"""``python -m rigdata.bench SUB ...``: the benchmarks without the rest of the CLI."""

from rigdata.cli import main

if __name__ == "__main__":  # pragma: no cover
    main(["bench", *__import__("sys").argv[1:]], prog_name="rigdata")
