"""Preview pictures a person can check at a glance."""

from rigdata.viz.previews import colorize_depth, label, tile_grid, to_rgb8

__all__ = ["colorize_depth", "label", "tile_grid", "to_rgb8"]
