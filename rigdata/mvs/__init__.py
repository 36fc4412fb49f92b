"""The multi-view stereo algorithm: the plane sweep of one reference view and its parts.

- :mod:`rigdata.mvs.options`: the enums of the MVS settings (cost, filter) and the settings a
  sweep reads (:class:`~rigdata.mvs.options.SweepSettings`, which ``MvsConfig`` satisfies).
- :mod:`rigdata.mvs.sweep`: the sweep (warp every source by each plane's homography, cost,
  aggregate over the sources, filter the slice, streaming argmin, sub-plane refinement) and
  the scheduling of many views on threads.
- :mod:`rigdata.mvs.sad`, :mod:`rigdata.mvs.zncc`: the per-view matching costs (numba kernels).
- :mod:`rigdata.mvs.bilateral`: the bilateral grid (Richardt et al. 2010) that filters each
  cost slice, and the exact joint bilateral filter it is measured against.
- :mod:`rigdata.mvs.torch_sweep`: the same sweep in torch (CPU or CUDA), batched over planes.

Layer: an algorithm package. It imports :mod:`rigdata.checks`, :mod:`rigdata.errors` and
:mod:`rigdata.geometry` only: no file I/O, nothing of ``io``, ``stages`` or above; the stage
(:mod:`rigdata.stages.mvs`) prepares the images and writes the outputs.
"""
