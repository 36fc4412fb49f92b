"""rigdata: ground-truth depth datasets from multi-phone rig captures (Du²Net data pipeline)."""

__version__ = "0.1.0"
__all__ = ["__version__"]
