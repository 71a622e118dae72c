"""The 19-keypoint plastic-bag skeleton: the single source of truth for names, edges and ring index sets.

Order runs from the handles to the bottom, as in the paper's PBPose labels. Each handle ring carries six
points (the paper fits a total-least-squares ring plane through them), walked from the front foot of the
handle over its top to the back foot, so consecutive ring points are neighbours on the loop.
"""

from __future__ import annotations

import numpy as np

RING_POINTS = ("front_foot", "front_mid", "front_top", "back_top", "back_mid", "back_foot")

KEYPOINT_NAMES: tuple[str, ...] = (
    *(f"left_ring_{p}" for p in RING_POINTS),
    *(f"right_ring_{p}" for p in RING_POINTS),
    "mouth_centre",
    "left_side_mid",
    "right_side_mid",
    "body_centre",
    "bottom_left",
    "bottom_centre",
    "bottom_right",
)
NUM_KEYPOINTS = len(KEYPOINT_NAMES)
KEYPOINT_INDEX = {name: i for i, name in enumerate(KEYPOINT_NAMES)}

LEFT_RING: tuple[int, ...] = tuple(range(0, 6))
RIGHT_RING: tuple[int, ...] = tuple(range(6, 12))
RINGS = {"left": LEFT_RING, "right": RIGHT_RING}
BODY: tuple[int, ...] = tuple(range(12, 19))


def _ring_edges(ring: tuple[int, ...]) -> list[tuple[int, int]]:
    return [(ring[i], ring[(i + 1) % len(ring)]) for i in range(len(ring))]


_K = KEYPOINT_INDEX
EDGES: tuple[tuple[int, int], ...] = tuple(
    _ring_edges(LEFT_RING)
    + _ring_edges(RIGHT_RING)
    + [
        (_K["left_ring_front_foot"], _K["mouth_centre"]),
        (_K["right_ring_front_foot"], _K["mouth_centre"]),
        (_K["left_ring_back_foot"], _K["left_side_mid"]),
        (_K["right_ring_back_foot"], _K["right_side_mid"]),
        (_K["mouth_centre"], _K["body_centre"]),
        (_K["left_side_mid"], _K["bottom_left"]),
        (_K["right_side_mid"], _K["bottom_right"]),
        (_K["body_centre"], _K["bottom_centre"]),
        (_K["bottom_left"], _K["bottom_centre"]),
        (_K["bottom_centre"], _K["bottom_right"]),
    ]
)


def adjacency() -> np.ndarray:
    """Symmetric 0/1 adjacency matrix (19, 19) of the skeleton, without self loops."""
    a = np.zeros((NUM_KEYPOINTS, NUM_KEYPOINTS), dtype=np.float32)
    for i, j in EDGES:
        a[i, j] = a[j, i] = 1.0
    return a


# ------------------------------------------------------------------------------------- symmetries
# The bag is mirror-symmetric left-right (across its width) and front-back (across its two film layers).
# Under each symmetry a keypoint's name maps to its mirror's name: "left" <-> "right" (rings, side mids,
# bottom corners), and a ring's "front_*" <-> "back_*". ``SYMMETRY_PERMUTATIONS[s][i]`` is the index of
# the keypoint that index i becomes under symmetry ``s``; every permutation is its own inverse, the two
# commute, and composing them is XOR of the indices in ``SYMMETRY_NAMES`` order (identity 0,
# left_right 1, front_back 2, both 3 = 1 ^ 2), the order of ``iim_lerobot.perception.pbpose.SYMMETRIES``.
# The front/back mirror of ``FRONT_LAYER_POINTS`` (points on the front film away from a seam) is the same
# point of the back film, which has no keypoint of its own: the permutation leaves them in place.
SYMMETRY_NAMES: tuple[str, ...] = ("identity", "left_right", "front_back", "both")
FRONT_LAYER_POINTS: tuple[int, ...] = (KEYPOINT_INDEX["mouth_centre"], KEYPOINT_INDEX["body_centre"])


def _name_permutation(*swaps: tuple[str, str]) -> tuple[int, ...]:
    def mirror(name: str) -> str:
        for a, b in swaps:
            if a in name:
                return name.replace(a, b)
            if b in name:
                return name.replace(b, a)
        return name

    return tuple(KEYPOINT_INDEX[mirror(n)] for n in KEYPOINT_NAMES)


_LEFT_RIGHT = _name_permutation(("left", "right"))
_FRONT_BACK = _name_permutation(("_front_", "_back_"))
SYMMETRY_PERMUTATIONS: dict[str, tuple[int, ...]] = {
    "identity": tuple(range(NUM_KEYPOINTS)),
    "left_right": _LEFT_RIGHT,
    "front_back": _FRONT_BACK,
    "both": tuple(_LEFT_RIGHT[j] for j in _FRONT_BACK),
}
