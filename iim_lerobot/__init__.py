"""iim-lerobot: the hardware-free core of Iterative Interactive Modeling for knotting plastic bags."""

__version__ = "0.1.0"
