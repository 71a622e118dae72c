"""Perception: sparse structure-from-motion of the side views and the grasp depth read from it.

``sfm`` (a package, one module per stage) imports pycolmap only when a cloud is built, so importing this
package stays cheap; its bag masks come from ``segmentation``, the project's one bag segmentation.
"""

from iim_lerobot.perception.sfm import GraspDepth, grasp_depth, sparse_cloud

__all__ = ["GraspDepth", "grasp_depth", "sparse_cloud"]
