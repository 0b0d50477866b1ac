"""MoCap and body-model file formats (NumPy only)."""
