"""Everything rigdata reads and writes, and where: capture manifests (:mod:`~rigdata.io.capture`,
with ``validate``), calibrations, JSON checked against ``schemas/`` (:mod:`~rigdata.io.jsonio`),
EXR and PNG images (:mod:`~rigdata.io.images`), bounded reading of regular files only
(:mod:`~rigdata.io.files`), temporaries and atomic replacement (:mod:`~rigdata.io.atomic`),
the rule for every file rigdata writes or deletes (:mod:`~rigdata.io.ownership`), the paths of
work, run, shard, truth and training folders (:mod:`~rigdata.io.layout`), and reading shards
(:mod:`~rigdata.io.shards`).

Layer: above ``geometry``; imports ``geometry``, ``checks``, ``errors`` and the package version.
"""
