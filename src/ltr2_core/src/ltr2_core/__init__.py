"""LTR2's ground floor: pure-Python helpers (atomic outputs, checks at the door) under every other package."""
