"""Geometry: camera calibrations (the project's one calibration file format), projection, back-projection."""
