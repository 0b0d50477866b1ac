"""Rotations and forward kinematics (NumPy and JAX twins), kinematic trees."""
