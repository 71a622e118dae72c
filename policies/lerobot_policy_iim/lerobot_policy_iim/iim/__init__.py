"""``iim``: the paper's whole decision loop from observations, composed of the parts above."""
