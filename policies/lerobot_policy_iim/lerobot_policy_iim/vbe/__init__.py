"""``iim_vbe``: the VBE-S / VBE-T baselines, an image classifier in place of G (paper section 4.1)."""
