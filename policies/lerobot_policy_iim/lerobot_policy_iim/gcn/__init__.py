"""``iim_gcn``: G, the task-progress GCN over the keypoint skeleton (p1 | p2 | end; paper section 3.3)."""
