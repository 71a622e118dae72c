"""Perception: sparse structure-from-motion of the side views and the grasp depth read from it.

``sfm`` imports pycolmap only when a cloud is built, so importing this package stays cheap.
"""

from iim_lerobot.perception.sfm import GraspDepth, grasp_depth, sparse_cloud

__all__ = ["GraspDepth", "grasp_depth", "sparse_cloud"]
