"""A small synthetic sample sequence (giga-tof sample OUT copies it)."""
