"""The bundled Du²Net reference trainer (PyTorch; install the ``train`` extra): the model
(:mod:`~rigdata.train.model`), losses and metrics, the data stream from shards
(:mod:`~rigdata.train.data`), checkpoints (:mod:`~rigdata.train.checkpoint`), training
(:mod:`~rigdata.train.trainer`) and evaluation (:mod:`~rigdata.train.evaluate`).

Layer: an algorithm package; imports ``io``, ``viz``, ``checks``, ``errors``.
"""
