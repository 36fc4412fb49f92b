"""Preview pictures a person can check at a glance: colour maps, labelled tiles
(:mod:`~rigdata.viz.previews`), the SfM preview (:mod:`~rigdata.viz.sfm`).

Layer: above ``io``; imports ``io`` and ``geometry``.
"""

from rigdata.viz.previews import colorize_depth, label, tile_grid, to_rgb8

__all__ = ["colorize_depth", "label", "tile_grid", "to_rgb8"]
