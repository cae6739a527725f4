"""LTR2 factor graphs."""
