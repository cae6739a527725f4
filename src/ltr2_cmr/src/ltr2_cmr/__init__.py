"""LTR2 cross-modal registration."""
