"""I/O: capture manifests, JSON with schemas, EXR/PNG images."""
