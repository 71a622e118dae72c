"""The iim-* commands."""
