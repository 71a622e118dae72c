"""The simulated world's ``environment_state`` (layout: ``iim_lerobot.task.state``): its size for this
bag mesh, and the vector read off a ``BagWorld``."""

from __future__ import annotations

import numpy as np

from iim_lerobot.sim.bag import build_bag_mesh
from iim_lerobot.sim.variants import BagParams
from iim_lerobot.task.primitives import ARMS
from iim_lerobot.task.state import STAGE_ADJUST, EnvState, decode_state, state_dim

# The mesh topology (vertex count and index sets) is the same for every bag size.
NUM_VERTICES = build_bag_mesh(BagParams()).points.shape[0]
STATE_DIM = state_dim(NUM_VERTICES)


def world_state(world, stage: int = STAGE_ADJUST, grasps: int = 0) -> EnvState:
    """The ground truth of a ``BagWorld`` as the env reports it (the env and the PBPose generator, which
    runs the expert outside any env, share it)."""
    return EnvState(
        stage=stage,
        grasps=grasps,
        gripper_right=world.gripper_pos("right"),
        gripper_left=world.gripper_pos("left"),
        filler_pose=world.filler_pose(),
        keypoints=world.keypoints_3d(),
        vertices=world.vertices,
        hooked={arm: world.hooked.get(arm) for arm in ARMS},
    )


def decode_world_state(vec: np.ndarray) -> EnvState:
    """``decode_state`` with the length of this mesh's vector checked."""
    return decode_state(vec, NUM_VERTICES)
