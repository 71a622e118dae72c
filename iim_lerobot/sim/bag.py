"""Procedural T-shirt bag mesh: a gusseted tube. Front and back panels are joined by two side gussets
folded inwards along their centre crease; the bottom is sealed through all layers; the U-shaped mouth is
cut between the two handles, and each handle is the gusseted column above the mouth (front film, folded
gusset, back film), sealed across its top. Built in the bag frame: x across the width, y from back (-) to
front (+), z from the bottom seal (0) up to the handle tops.

The rest shape is the bag opened round its filler: the gussets unfolded just above the bottom seal, and in
each handle the front and back layers parted along a quarter ellipse that closes at the sealed top, with the
gusset folding back in as they close. That parting is the handle's loop, about as wide as the gusset is
deep. ``gusset_depth=0`` builds the flat "pillow" bag (front and back joined at the side edges, no gusset):
its handles open only as far as the film bends, a slit; it is kept as the reference the benchmarks measure
the T-shirt bag against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from iim_lerobot.sim.variants import BagParams
from iim_lerobot.task.skeleton import KEYPOINT_NAMES, RING_POINTS

BODY_ROWS = 5  # rows of quads from the bottom seal to the mouth
HANDLE_ROWS = 5  # rows of quads from the mouth to the sealed handle top: the loop's resolution
MOUTH_COLS = 4  # columns of quads across the mouth between the two handles
GUSSET_COLS = 1  # columns of quads in each half of a side gusset (1: the crease is its only inner fold line)
OPEN_HEIGHT = 0.2  # of the body length: where the rest shape's gussets have unfolded above the bottom seal
REST_PARTING = 1.0  # how far the rest shape's gussets are unfolded (1: the bag opened to width x depth)
BULGE = 0.03  # m, extra parting of the panels at mid-width in the rest shape (the film round the filler)
# The flat bag (no gusset): its panels bulge round the filler, and its handle layers keep a small gap so each
# loop starts as a slit, not as two coincident films.
FLAT_BULGE = 0.05
FLAT_HANDLE_GAP = 0.006


SIDES = ("left", "right")


@dataclass(frozen=True)
class BagMesh:
    points: np.ndarray  # (V, 3) rest positions in the bag frame
    triangles: np.ndarray  # (T, 3) vertex indices
    texcoord: np.ndarray  # (V, 2)
    keypoint_vertex: np.ndarray  # (19,) the vertex carrying each skeleton keypoint
    handle_vertices: dict[str, np.ndarray]  # "left"/"right" -> every vertex above the mouth, seal included
    handle_front: dict[str, np.ndarray]  # front layer of each handle column (excluding mouth row and seal)
    handle_back: dict[str, np.ndarray]
    handle_gusset: dict[str, np.ndarray]  # the gusset of each handle column (excluding the seal)
    apex: dict[str, np.ndarray]  # sealed top row of each handle
    bottom: np.ndarray  # bottom seal vertices
    gusset_crease: dict[str, np.ndarray]  # "left"/"right" -> the crease vertices of each side gusset, by row


def _front_columns(p: BagParams) -> tuple[np.ndarray, int]:
    """x of the front (and back) panel's vertex columns, and how many lie in each handle (the outer edge
    included). A gusseted handle has columns at the gusset's fold depths, so the sealed layers meet vertex
    to vertex."""
    W, hw, half = p.width, p.handle_width, p.gusset_depth / 2
    offsets = (
        [half * k / GUSSET_COLS for k in range(GUSSET_COLS + 1)] + [hw] if half > 0 else [0.0, hw / 2, hw]
    )
    left = [-W / 2 + o for o in offsets]
    mouth = np.linspace(-W / 2 + hw, W / 2 - hw, MOUTH_COLS + 1)[1:-1]
    xs = np.array([*left, *mouth, *[-x for x in reversed(left)]])
    return xs, len(offsets)


def _quarter_ellipse(half: float, length: float, k: int) -> tuple[float, float]:
    """(parting scale, height above the mouth) of handle row ``k``: a quarter ellipse from the mouth (fully
    parted) to the seal (closed) whose arc length is the handle length laid flat."""
    phi = np.linspace(0.0, np.pi / 2, 201)

    def arc(a: float) -> float:
        y, z = half * np.cos(phi), a * np.sin(phi)
        return float(np.sum(np.hypot(np.diff(y), np.diff(z))))

    lo, hi = 0.2 * length, length
    for _ in range(40):  # the height whose arc is the flat length
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if arc(mid) < length else (lo, mid)
    # rows evenly spaced along the arc, not along the angle
    a = (lo + hi) / 2
    y, z = half * np.cos(phi), a * np.sin(phi)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(y), np.diff(z)))])
    f = np.interp(k / HANDLE_ROWS * s[-1], s, phi)
    return float(np.cos(f)), float(a * np.sin(f))


def _body_rows(half: float, length: float) -> list[tuple[float, float]]:
    """(height, parting) of each body row: the gussets unfold over the lowest ``OPEN_HEIGHT`` of the body,
    and the rows are spaced along the film of the side fold (parted by ``half`` when open), so the body's
    film is ``length`` long laid flat."""
    z = np.linspace(0.0, length, 2001)
    r = np.sin(np.pi / 2 * np.minimum(1.0, z / (OPEN_HEIGHT * length)))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(z), np.diff(half * r)))])
    rows = np.interp(np.linspace(0.0, length, BODY_ROWS + 1), s, z)
    return [(float(zj), float(np.interp(zj, z, r))) for zj in rows]


def build_bag_mesh(p: BagParams) -> BagMesh:
    W, Lb, Hl = p.width, p.body_length, p.handle_length
    half = p.gusset_depth / 2
    xs, nh = _front_columns(p)
    n = len(xs)
    handle_cols = {"left": range(0, nh), "right": range(n - nh, n)}
    pts: list[tuple[float, float, float]] = []
    uv: list[tuple[float, float]] = []
    at: dict[tuple[float, float, float], int] = {}  # merged vertices of the seals, by rounded position

    def vertex(pos: tuple[float, float, float], u: float, sealed: bool) -> int:
        key = tuple(round(c, 9) for c in pos)
        if sealed and key in at:
            return at[key]
        pts.append(pos)
        uv.append((u, pos[2] / (Lb + Hl)))
        if sealed:
            at[key] = len(pts) - 1
        return len(pts) - 1

    def bulge(x: float) -> float:
        return (BULGE if half > 0 else FLAT_BULGE) * np.sin(np.pi * (x + W / 2) / W)

    def ring_of(z: float, r: float, cols: range | None, sealed: bool) -> dict[tuple, int]:
        """The vertices of one row round the tube at height z and parting r (0 flat, 1 open): keys
        ("F", i), ("B", i) for the panels' columns and ("G", side, k) for each gusset's inner fold lines
        (k = GUSSET_COLS is the crease). ``cols``
        limits the row to one handle's columns (its gusset included when it reaches the side)."""
        row: dict[tuple, int] = {}
        for i in cols if cols is not None else range(n):
            x = xs[i]
            y = r * (half + bulge(x))
            edge = i in (0, n - 1)
            shared = sealed or (edge and half == 0)
            row[("F", i)] = vertex((x, y, z), 0.5 * (x / W + 0.5), sealed or shared)
            row[("B", i)] = vertex((x, -y, z), 0.5 + 0.5 * (x / W + 0.5), sealed or shared)
        if half > 0:
            for side, i in (("left", 0), ("right", n - 1)):
                if ("F", i) not in row:
                    continue
                inward = 1.0 if side == "left" else -1.0
                fold = np.array([xs[i], r * half])  # the front fold; the back fold is its mirror in y
                crease = np.array([xs[i] + inward * half * np.sqrt(max(0.0, 1.0 - r * r)), 0.0])
                for k in range(1, 2 * GUSSET_COLS):
                    f = k / GUSSET_COLS
                    xy = (
                        fold + f * (crease - fold) if f <= 1 else crease + (f - 1) * (fold * [1, -1] - crease)
                    )
                    row[("G", side, k)] = vertex((float(xy[0]), float(xy[1]), z), 0.5, sealed)
        return row

    # body: rows 0 (the bottom seal, all layers one vertex per column) to BODY_ROWS (the mouth)
    body = []
    rows_zr = _body_rows(half * REST_PARTING, Lb)
    for j, (z, r) in enumerate(rows_zr):
        body.append(ring_of(z, REST_PARTING * r, None, sealed=(j == 0)))
    mouth_z = rows_zr[-1][0]
    handles: dict[str, list[dict]] = {}
    for h, cols in handle_cols.items():
        rows = [body[-1]]
        for k in range(1, HANDLE_ROWS + 1):
            r, dz = _quarter_ellipse(REST_PARTING * half if half > 0 else FLAT_HANDLE_GAP, Hl, k)
            r = REST_PARTING * r if k < HANDLE_ROWS else 0.0
            rows.append(ring_of(mouth_z + dz, r, cols, sealed=(k == HANDLE_ROWS)))
        handles[h] = rows

    tris: list[tuple[int, int, int]] = []
    seen: set[frozenset] = set()

    def tri(a: int, b: int, c: int) -> None:
        if len({a, b, c}) == 3 and frozenset((a, b, c)) not in seen:
            seen.add(frozenset((a, b, c)))
            tris.append((a, b, c))

    def quad(a: int, b: int, c: int, d: int) -> None:
        tri(a, b, c)
        tri(a, c, d)

    def strip(lo: dict, hi: dict, cols: list[int]) -> None:
        """Quads between two rows round the tube (or round one handle's columns): the front panel left to
        right, the right gusset, the back panel right to left, the left gusset; outward normals throughout."""
        gusset = {
            s: [("G", s, k) for k in range(1, 2 * GUSSET_COLS)] if ("G", s, 1) in hi else [] for s in SIDES
        }
        loop: list[tuple] = [("F", i) for i in cols] + gusset["right"]
        loop += [("B", i) for i in reversed(cols)] + gusset["left"]
        closed = cols[0] == 0 and cols[-1] == n - 1  # the whole tube
        pairs = list(zip(loop, loop[1:] + loop[:1], strict=True))
        for ka, kb in pairs:
            if not closed:
                # one handle: no film across the mouth cut (between its inner front and back columns)
                inner = cols[-1] if cols[0] == 0 else cols[0]
                if {ka, kb} == {("F", inner), ("B", inner)}:
                    continue
                if ka[0] == kb[0] and ka[0] in "FB" and abs(ka[1] - kb[1]) != 1:
                    continue
            quad(lo[ka], lo[kb], hi[kb], hi[ka])

    for j in range(BODY_ROWS):
        strip(body[j], body[j + 1], list(range(n)))
    for h, cols in handle_cols.items():
        for k in range(HANDLE_ROWS):
            strip(handles[h][k], handles[h][k + 1], list(cols))

    mid_col = n // 2
    ring_col = {
        "left": nh - 2,
        "right": n - nh + 1,
    }  # the crease depth column: clear of the gusset folding in
    levels = {"foot": 0, "mid": HANDLE_ROWS // 2, "top": HANDLE_ROWS - 1}
    kp: dict[str, int] = {}
    for h in ("left", "right"):
        for name in RING_POINTS:
            layer, level = name.split("_")
            kp[f"{h}_ring_{name}"] = handles[h][levels[level]][
                ("F" if layer == "front" else "B", ring_col[h])
            ]
    top = body[-1]
    kp["mouth_centre"] = top[("F", mid_col)]
    # the side of a gusseted bag is its gusset: the side points sit on its crease, which the front/back
    # mirror maps onto itself as the flat bag's side seam is
    mid = body[BODY_ROWS // 2]
    kp["left_side_mid"] = mid[("G", "left", GUSSET_COLS)] if half > 0 else mid[("F", 0)]
    kp["right_side_mid"] = mid[("G", "right", GUSSET_COLS)] if half > 0 else mid[("F", n - 1)]
    kp["body_centre"] = body[BODY_ROWS // 2][("F", mid_col)]
    kp["bottom_left"] = body[0][("F", 0)]
    kp["bottom_centre"] = body[0][("F", mid_col)]
    kp["bottom_right"] = body[0][("F", n - 1)]

    def collect(rows: list[dict], layer: str) -> np.ndarray:
        return np.array(sorted({v for row in rows for key, v in row.items() if key[0] in layer}), dtype=int)

    crease = {
        s: np.array([row[("G", s, GUSSET_COLS)] for row in body if ("G", s, 1) in row], dtype=int)
        for s in SIDES
    }
    return BagMesh(
        points=np.asarray(pts, dtype=float),
        triangles=np.asarray(tris, dtype=int),
        texcoord=np.asarray(uv, dtype=float),
        keypoint_vertex=np.array([kp[name] for name in KEYPOINT_NAMES], dtype=int),
        handle_vertices={h: collect(r[1:], "FBG") for h, r in handles.items()},
        handle_front={h: collect(r[1:-1], "F") for h, r in handles.items()},
        handle_back={h: collect(r[1:-1], "B") for h, r in handles.items()},
        handle_gusset={h: collect(r[1:-1], "G") for h, r in handles.items()},
        apex={h: collect(r[-1:], "FBG") for h, r in handles.items()},
        bottom=collect(body[:1], "FBG"),
        gusset_crease=crease,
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
