"""Pipeline stages. Each module has a ``run(...)`` that returns its outputs; the CLI and
the Dask runner both call these and hold no logic of their own."""
