"""``iim_sam``: φ, the spatial action maps over 16 rotations that score grasp pixels (paper section 3.3)."""
