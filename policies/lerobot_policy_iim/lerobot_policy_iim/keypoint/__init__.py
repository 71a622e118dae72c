"""``iim_keypoint``: f, the RLE keypoint detector of the 19-keypoint skeleton (paper section 3.2)."""
