"""Layout of ``environment_state``: the privileged ground truth the oracle reads (never the learned policies).

=========  ======  ===========================================================
slice      size    content
=========  ======  ===========================================================
0          1       stage: 0 adjusting, 1 knot action 1 next, 2 knot action 2 next, 3 done
1          1       grasps used so far
2:5        3       right gripper position (m, table frame)
5:8        3       left gripper position
8:15       7       filler pose (position, quaternion w x y z)
15:17      2       the handle ring each finger is in (right, left): 0 the mesh's ``left`` handle, 1 its
                   ``right`` one, -1 none (before insert-and-lift)
17:74      57      the 19 skeleton keypoints in 3-D, row-major (19, 3)
74:        3 V     every film vertex (V: the bag mesh's vertex count, ``sim.state.NUM_VERTICES``), (V, 3)
=========  ======  ===========================================================

Why 15:17: after knot action 1 both sealed tops can hang about as far from each gripper, so which loop a
finger holds cannot be read off the film's shape (the expert misread it in 2 of 366 action-2 states when
it guessed by distance); the world knows it from the insertion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from iim_lerobot.task.primitives import ARMS
from iim_lerobot.task.skeleton import NUM_KEYPOINTS

HEADER_DIM = 17 + 3 * NUM_KEYPOINTS  # everything before the vertices

STAGE_ADJUST, STAGE_KNOT1, STAGE_KNOT2, STAGE_DONE = 0, 1, 2, 3
HOOKED_CODES = {None: -1, "left": 0, "right": 1}  # ring name -> code in slice 15:17


@dataclass
class EnvState:
    stage: int
    grasps: int
    gripper_right: np.ndarray
    gripper_left: np.ndarray
    filler_pose: np.ndarray
    keypoints: np.ndarray
    vertices: np.ndarray
    hooked: dict[str, str | None] = field(default_factory=lambda: {"right": None, "left": None})


def encode_state(s: EnvState) -> np.ndarray:
    return np.concatenate(
        [
            [s.stage, s.grasps],
            s.gripper_right,
            s.gripper_left,
            s.filler_pose,
            [HOOKED_CODES[s.hooked.get("right")], HOOKED_CODES[s.hooked.get("left")]],
            s.keypoints.ravel(),
            s.vertices.ravel(),
        ]
    ).astype(np.float32)


_RING_OF_CODE = {c: r for r, c in HOOKED_CODES.items()}


def _ring_of_code(arm: str, code: float) -> str | None:
    if code not in _RING_OF_CODE:
        raise ValueError(
            f"environment_state[15:17]: the {arm} finger's ring code {code:g} is not one of -1, 0, 1"
        )
    return _RING_OF_CODE[int(code)]


def state_dim(num_vertices: int) -> int:
    """Length of ``environment_state`` for a bag mesh of ``num_vertices`` vertices."""
    return HEADER_DIM + 3 * num_vertices


def decode_state(vec: np.ndarray, num_vertices: int | None = None) -> EnvState:
    """The fields of an ``environment_state`` vector. With ``num_vertices`` its length must be exactly that
    mesh's; without, any whole number of vertices after the header is read."""
    v = np.asarray(vec, dtype=np.float64).reshape(-1)
    if num_vertices is not None and v.shape != (state_dim(num_vertices),):
        raise ValueError(
            f"environment_state must have length {state_dim(num_vertices)}, got shape {np.shape(vec)}"
        )
    if v.size <= HEADER_DIM or (v.size - HEADER_DIM) % 3:
        raise ValueError(
            f"environment_state must have {HEADER_DIM} header values and 3 per film vertex, got shape "
            f"{np.shape(vec)}"
        )
    return EnvState(
        stage=int(round(v[0])),
        grasps=int(round(v[1])),
        gripper_right=v[2:5],
        gripper_left=v[5:8],
        filler_pose=v[8:15],
        keypoints=v[17:HEADER_DIM].reshape(NUM_KEYPOINTS, 3),
        vertices=v[HEADER_DIM:].reshape(-1, 3),
        hooked={arm: _ring_of_code(arm, c) for arm, c in zip(ARMS, v[15:17], strict=True)},
    )
