"""Procedural T-shirt bag mesh: front and back film joined at the side seams and the bottom seam, an
open mouth, and two handle strips whose front and back layers are sealed at the top, so each handle is
a loop a gripper can go through. Built in the bag frame: x across the width, y from back (-) to front
(+), z from the bottom seam (0) up to the handle tops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iim_lerobot.sim.variants import BagParams
from iim_lerobot.task.skeleton import KEYPOINT_NAMES, RING_POINTS

BODY_ROWS = 7  # rows of quads from the bottom seam to the mouth
HANDLE_ROWS = 4  # rows of quads from the mouth to the sealed handle top
MOUTH_COLS = 6  # columns of quads across the mouth between the two handles
BULGE = 0.05  # m, half opening of the rest shape: the film is modelled inflated round the filler, not flat


@dataclass(frozen=True)
class BagMesh:
    points: np.ndarray  # (V, 3) rest positions in the bag frame
    triangles: np.ndarray  # (T, 3) vertex indices
    texcoord: np.ndarray  # (V, 2)
    keypoint_vertex: np.ndarray  # (19,) the vertex carrying each skeleton keypoint
    handle_vertices: dict[str, np.ndarray]  # "left"/"right" -> vertices above the mouth
    handle_front: dict[str, np.ndarray]  # front layer of each handle strip (excluding the sealed top)
    handle_back: dict[str, np.ndarray]
    apex: dict[str, np.ndarray]  # sealed top row of each handle
    bottom: np.ndarray  # bottom seam vertices


def build_bag_mesh(p: BagParams) -> BagMesh:
    W, Lb, Hl, hw = p.width, p.body_length, p.handle_length, p.handle_width
    xs = np.concatenate(
        [
            [-W / 2, -W / 2 + hw / 2],
            np.linspace(-W / 2 + hw, W / 2 - hw, MOUTH_COLS + 1),
            [W / 2 - hw / 2, W / 2],
        ]
    )
    nx = len(xs) - 1
    zs = np.linspace(0.0, Lb, BODY_ROWS + 1)
    hz = np.linspace(Lb, Lb + Hl, HANDLE_ROWS + 1)
    zones = {"left": range(0, 3), "right": range(nx - 2, nx + 1)}
    pts: list[tuple[float, float, float]] = []
    uv: list[tuple[float, float]] = []
    idx: dict[tuple[str, int, int], int] = {}

    def add(key, p3, shared: bool):
        idx[key] = len(pts)
        pts.append(p3)
        side = 0.0 if key[0] == "F" else 0.5
        uv.append((side + 0.5 * (p3[0] / W + 0.5), p3[2] / (Lb + Hl)))
        if shared:
            idx[("B", key[1], key[2])] = idx[key]

    def bulge(x: float) -> float:
        return BULGE * np.sin(np.pi * (x + W / 2) / W)

    for j, z in enumerate(zs):
        ramp = min(1.0, z / (0.12 * Lb))
        for i, x in enumerate(xs):
            if j == 0 or i in (0, nx):
                add(("F", i, j), (x, 0.0, z), shared=True)
            else:
                y = bulge(x) * ramp
                add(("F", i, j), (x, y, z), shared=False)
                idx[("B", i, j)] = len(pts)
                pts.append((x, -y, z))
                uv.append((0.5 + 0.5 * (x / W + 0.5), z / (Lb + Hl)))
    for zone in zones.values():
        for k in range(1, HANDLE_ROWS + 1):
            z = hz[k]
            for i in zone:
                x = xs[i]
                if k == HANDLE_ROWS:
                    add(("F", i, BODY_ROWS + k), (x, 0.0, z), shared=True)
                else:
                    # Handle layers keep a small gap so the loop starts open, as a real handle hole does.
                    y = bulge(x) * (1 - k / HANDLE_ROWS) + 0.006
                    add(("F", i, BODY_ROWS + k), (x, y, z), shared=False)
                    idx[("B", i, BODY_ROWS + k)] = len(pts)
                    pts.append((x, -y, z))
                    uv.append((0.5 + 0.5 * (x / W + 0.5), z / (Lb + Hl)))

    tris: list[tuple[int, int, int]] = []

    def quad(side: str, i: int, j: int):
        a, b = idx[(side, i, j)], idx[(side, i + 1, j)]
        c, d = idx[(side, i + 1, j + 1)], idx[(side, i, j + 1)]
        if side == "B":  # keep outward normals on both layers
            a, b, c, d = b, a, d, c
        for t in ((a, b, c), (a, c, d)):
            if len(set(t)) == 3:
                tris.append(t)

    for side in "FB":
        for j in range(BODY_ROWS):
            for i in range(nx):
                quad(side, i, j)
        for zone in zones.values():
            cols = list(zone)
            for k in range(HANDLE_ROWS):
                for i in cols[:-1]:
                    quad(side, i, BODY_ROWS + k)

    mid_col, mid_row, top = nx // 2, BODY_ROWS // 2, BODY_ROWS
    ring_rows = {"foot": top, "mid": top + 2, "top": top + 3}
    kp: dict[str, int] = {}
    for ring, col in (("left", 1), ("right", nx - 1)):
        for name in RING_POINTS:
            layer, level = name.split("_")
            kp[f"{ring}_ring_{name}"] = idx[("F" if layer == "front" else "B", col, ring_rows[level])]
    kp["mouth_centre"] = idx[("F", mid_col, top)]
    kp["left_side_mid"] = idx[("F", 0, mid_row)]
    kp["right_side_mid"] = idx[("F", nx, mid_row)]
    kp["body_centre"] = idx[("F", mid_col, mid_row)]
    kp["bottom_left"] = idx[("F", 0, 0)]
    kp["bottom_centre"] = idx[("F", mid_col, 0)]
    kp["bottom_right"] = idx[("F", nx, 0)]

    def collect(zone, layers, rows):
        out = {idx[(s, i, r)] for s in layers for i in zone for r in rows}
        return np.array(sorted(out), dtype=int)

    handle_rows = range(top + 1, top + HANDLE_ROWS + 1)
    strip_rows = range(top + 1, top + HANDLE_ROWS)
    return BagMesh(
        points=np.asarray(pts, dtype=float),
        triangles=np.asarray(tris, dtype=int),
        texcoord=np.asarray(uv, dtype=float),
        keypoint_vertex=np.array([kp[n] for n in KEYPOINT_NAMES], dtype=int),
        handle_vertices={k: collect(z, "FB", handle_rows) for k, z in zones.items()},
        handle_front={k: collect(z, "F", strip_rows) for k, z in zones.items()},
        handle_back={k: collect(z, "B", strip_rows) for k, z in zones.items()},
        apex={k: collect(z, "F", [top + HANDLE_ROWS]) for k, z in zones.items()},
        bottom=collect(range(nx + 1), "F", [0]),
    )


# A handle layer has only 3 x 3 vertices about 4 cm apart, so a check against its vertices alone would call
# a point in the middle of the film up to ~28 mm off it. The knot's checks and goals use points spread over
# the layer's triangles instead: barycentric steps of 1 / LAYER_SAMPLE_STEPS, about 5 mm on a 4 cm edge.
LAYER_SAMPLE_STEPS = 8
_BARY = np.array(
    [(i, j, LAYER_SAMPLE_STEPS - i - j) for i in range(LAYER_SAMPLE_STEPS + 1)
     for j in range(LAYER_SAMPLE_STEPS + 1 - i)], dtype=float) / LAYER_SAMPLE_STEPS  # fmt: skip


def layer_triangles(mesh: BagMesh, layer: np.ndarray) -> np.ndarray:
    """The triangles (T, 3) of ``mesh`` whose three vertices all belong to ``layer`` (vertex indices, e.g.
    ``mesh.handle_back["left"]``): the film of that layer."""
    inside = np.isin(mesh.triangles, np.asarray(layer)).all(axis=1)
    if not inside.any():
        raise ValueError(f"layer_triangles: no triangle of the mesh lies in the layer {np.asarray(layer)}")
    return mesh.triangles[inside]


def layer_surface(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Points (T * K, 3) spread over the film of ``triangles`` (``layer_triangles``) at the current
    ``vertices`` (V, 3); its corners are the layer's vertices."""
    return np.einsum("kc,tcd->tkd", _BARY, np.asarray(vertices)[triangles]).reshape(-1, 3)
