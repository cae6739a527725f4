"""LTR2 simulated campus."""
