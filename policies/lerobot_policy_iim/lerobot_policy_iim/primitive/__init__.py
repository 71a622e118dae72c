"""``iim_primitive``: the learned knot primitives, 4-layer CNNs from a wrist view to a knot goal (3.4)."""
