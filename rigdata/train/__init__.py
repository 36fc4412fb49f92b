"""The bundled Du²Net reference trainer (PyTorch; install the ``train`` extra)."""
