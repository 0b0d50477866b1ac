"""Refining files, streaming, weight export (NumPy, ONNX, official layout)."""
