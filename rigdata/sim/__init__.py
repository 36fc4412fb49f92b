"""The rig simulator: random scenes (:mod:`~rigdata.sim.scene`, textures), a virtual five-phone
rig (:mod:`~rigdata.sim.rig`), thin-lens dual-pixel rendering (:mod:`~rigdata.sim.render`),
and the captures with their exact truth (:mod:`~rigdata.sim.simulate`).

Layer: an algorithm package; imports ``io``, ``viz``, ``geometry``, ``errors``.
"""
