"""rigdata: ground-truth depth datasets from multi-phone rig captures (Du²Net data pipeline)."""

import os as _os

# numba: the TBB layer on these machines is too old and warns; OpenMP (libgomp) works
_os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

__version__ = "0.1.0"
__all__ = ["__version__"]
