"""The COLMAP side of SfM (pycolmap 4.x): database, matching, mapping, the adapter to
rigdata's rig adjustment, and the model writer.

**No rig metadata goes into COLMAP.** Every view is its own camera with a trivial rig
and frame. COLMAP 3.12/4.x's incremental mapper with rigs in the database fails
sporadically ("Rig with ID N does not exist", colmap/colmap issue 3580): on unseen
``small`` captures half of the first attempts died that way, and the retries were
degenerate. The usual workaround is to map without rigs and impose the rig afterwards.
rigdata does that. :func:`scale_to_metric` scales the rig-free model so that each
phone's wide<->tele distance matches the prior ``cam_from_rig`` (median over the
phones). :func:`refine_with_priors` (see :mod:`rigdata.geometry.rig_ba`) then adjusts
one pose per phone, with that prior held constant, so the result is a metric rig
again. The written model keeps trivial rigs: ``calibration.json`` is the contract, and
the COLMAP model is for inspection.

Pixel convention: COLMAP puts the top-left pixel *corner* at (0, 0), rigdata the
top-left pixel *centre*. The +-0.5 conversion is :func:`rigdata.sfm.convert.colmap_pixel`, used everywhere.

One module per concern: :mod:`~rigdata.sfm.database` (features, matches, initial pairs, the
log), :mod:`~rigdata.sfm.mapping` (COLMAP's mapper, retriangulation, its adjustment),
:mod:`~rigdata.sfm.rig` (metric scale, registration through the rig, the prior adjustment),
:mod:`~rigdata.sfm.convert` (pixels, cameras, poses, the model writer and reader). The stage
(:mod:`rigdata.stages.sfm`) runs the attempts and checks them.

Layer: an algorithm package; imports ``io``, ``geometry``, ``errors`` (and pycolmap).
"""
