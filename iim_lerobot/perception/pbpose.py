"""PBPose-style keypoint data from the simulated bag world (paper section 3.2), as a LeRobot dataset.

The paper's PBPose holds 43,200 hand-labelled images of four bags that vary in background, knotting
state, filled ("occupied") state, illumination, placement (standing or lying) and view angle, each with
19 keypoints, their visibility and a bounding box. Here every scene is one simulated bag state (one
LeRobot episode) seen from ``views_per_scene`` random cameras (its frames). Per scene: the bag variant,
the filler, the placement (``reset(pose="upright")`` or a random drop), optionally the in-air initial
stage of the knot (ground-truth insert-and-lift) and the table texture; per view: the camera pose and
field of view, the light and the headlight. All of it follows from ``(seed, scene index)``.

What the simulator cannot produce, said plainly (also in ``datasets/pbpose.md``):
- a tied knot: the knot is a proxy in the sim (``BagWorld.knot_action``), so the knotting states are
  ``untied`` and ``initial_stage`` (hanging on both grippers after insert-and-lift);
- an empty bag: a bag needs a filler body in this world (``BagParams.validate``); the emptiest state is a
  20 g matchbox-sized ``light`` filler;
- backgrounds other than the table top: the scene has no walls or clutter, so above the table edge the
  background is MuJoCo's black clear colour; the table texture and colour are what varies;
- shadows (rendering has none, it is ~30x faster on the CPU) and camera noise or blur.

Labelling convention. The bag mesh is symmetric: mirroring it left-right or front-back maps the film
onto itself, so which handle is "left" (and which layer is "front") cannot be told from an image, and a
detector trained on mesh identities would have to guess between mirrored answers. PBPose's labels are
therefore view-canonical, as a person labelling photographs would write them: the ``front`` points lie
on the film layer facing the camera and the ``left`` ring / side / corner are those on the image's left.
The mesh-identity keypoints are kept in ``label.keypoints_mesh`` and the relabelling used in
``label.symmetry`` (``SYMMETRIES``), so multi-view code that needs identities can recover them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from iim_lerobot.sim.variants import VARIANTS, Filler  # noqa: E402
from iim_lerobot.task import cameras as rig  # noqa: E402
from iim_lerobot.task.skeleton import (  # noqa: E402
    EDGES,
    KEYPOINT_INDEX,
    KEYPOINT_NAMES,
    LEFT_RING,
    NUM_KEYPOINTS,
    RIGHT_RING,
    RINGS,
)

TASK = "Detect the 19 skeleton keypoints of the plastic bag"
SIDECAR = "meta/pbpose.json"
CAMERA = "side_00"  # the one side camera of the generator's worlds; moved to every random view

VARIANT_NAMES: tuple[str, ...] = ("white", "red", "black", "grey")
# Filled states: the paper's fillers (cloths, paperboard, bottles, tape, batteries) as the three rigid
# fillers of the variants plus a 20 g "light" one, the nearest this world has to an empty bag.
FILLERS: dict[str, Filler] = {
    "box": Filler("box", (0.07, 0.025, 0.06), 0.3),
    "bottle": Filler("bottle", (0.035, 0.07), 0.35),
    "flat_box": Filler("box", (0.08, 0.03, 0.04), 0.4),
    "light": Filler("box", (0.03, 0.02, 0.02), 0.02),
}
FILLER_NAMES: tuple[str, ...] = tuple(FILLERS)
BACKGROUNDS: tuple[str, ...] = ("wood", "plain", "checker", "blotches", "stripes")
PLACEMENTS: tuple[str, ...] = ("lying", "standing", "in_air")
KNOT_STATES: tuple[str, ...] = ("untied", "initial_stage")
SYMMETRIES: tuple[str, ...] = ("identity", "left_right", "front_back", "both")
SPLITS: tuple[str, ...] = ("train", "val", "test")
ILLUMINATION_NAMES = (
    "light_diffuse",
    "head_ambient",
    "head_diffuse",
    "light_elevation_deg",
    "light_azimuth_deg",
)
VIEW_NAMES = ("azimuth_deg", "elevation_deg", "distance_m", "fovy_deg", "roll_deg")
CAMERA_NAMES = ("fx", "fy", "cx", "cy", *(f"T_world_camera_{r}{c}" for r in range(3) for c in range(4)))

# COCO visibility, kept as is in ``observation.keypoints[:, 2]``: 2 visible, 1 in the image but hidden
# (by other film, the filler, a gripper), 0 outside the image (x, y still the true projection here).
VISIBLE, OCCLUDED, OUTSIDE = 2.0, 1.0, 0.0
DEPTH_TOLERANCE = 0.015  # m, as BagWorld.keypoints_2d: a film vertex within this of the depth map is seen
MIN_KEYPOINTS_IN_VIEW = 15  # a random view is redrawn until this many keypoints lie inside the image
_LEFT_GROUP = (*LEFT_RING, KEYPOINT_INDEX["left_side_mid"], KEYPOINT_INDEX["bottom_left"])
_RIGHT_GROUP = (*RIGHT_RING, KEYPOINT_INDEX["right_side_mid"], KEYPOINT_INDEX["bottom_right"])


@dataclass
class PBPoseConfig:
    """What to generate. The defaults make 4 x 40 x 12 = 1,920 images (about 6 minutes on one core).

    Args:
        variants: bag variants, names of ``iim_lerobot.sim.variants.VARIANTS``; scenes are balanced.
        scenes_per_variant: bag states (episodes) per variant.
        views_per_scene: random camera views (frames) of each state.
        image_size: (height, width) of the rendered images.
        seed: everything (physics, factors, views, splits) follows from it and the scene index.
        p_standing: probability that a scene is set down upright (else dropped from the air).
        p_in_air: probability that a standing scene is then lifted on both grippers (knot initial stage).
        p_adjusted: probability that a dropped scene is then adjusted by the simulation expert (up to
            ``max_adjust_steps`` pick-and-place steps, fewer when it declares the end): the partly adjusted
            and adjusted standing bags the detector meets inside the IIM loop. A bag set upright is not
            one of them: p2 leaves its handles stretched apart and the body pulled long. An adjusted bag
            the expert ended on is lifted like a standing one (``p_in_air``), by the expert's end step.
        max_adjust_steps: the most expert steps of an adjusted scene (drawn uniformly from 1 to this).
        fillers: filled states to draw from (``FILLERS``).
        split_fractions: train / val / test share of the scenes of each variant.
    """

    variants: tuple[str, ...] = VARIANT_NAMES
    scenes_per_variant: int = 40
    views_per_scene: int = 12
    image_size: tuple[int, int] = (120, 160)
    seed: int = 0
    p_standing: float = 0.5
    p_in_air: float = 0.3
    p_adjusted: float = 0.5
    max_adjust_steps: int = 6
    fillers: tuple[str, ...] = FILLER_NAMES
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)

    def validate(self) -> PBPoseConfig:
        unknown = [v for v in self.variants if v not in VARIANT_NAMES]
        if unknown or not self.variants:
            raise ValueError(
                f"PBPoseConfig.variants {list(self.variants)}: must be a non-empty subset of "
                f"{list(VARIANT_NAMES)}"
            )
        bad = [f for f in self.fillers if f not in FILLERS]
        if bad or not self.fillers:
            raise ValueError(f"PBPoseConfig.fillers {list(self.fillers)}: must be a subset of {FILLER_NAMES}")
        if self.scenes_per_variant < 1 or self.views_per_scene < 1:
            raise ValueError(
                f"PBPoseConfig: scenes_per_variant={self.scenes_per_variant} and "
                f"views_per_scene={self.views_per_scene} must be >= 1"
            )
        h, w = self.image_size
        if not (16 <= h <= 480 and 16 <= w <= 640):
            raise ValueError(f"PBPoseConfig.image_size={self.image_size} must lie within 16x16 .. 480x640")
        if self.max_adjust_steps < 1:
            raise ValueError(f"PBPoseConfig.max_adjust_steps={self.max_adjust_steps} must be >= 1")
        for name in ("p_standing", "p_in_air", "p_adjusted"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PBPoseConfig.{name}={getattr(self, name)} must lie in [0, 1]")
        fr = self.split_fractions
        if len(fr) != 3 or min(fr) < 0 or abs(sum(fr) - 1.0) > 1e-6:
            raise ValueError(f"PBPoseConfig.split_fractions={fr} must be 3 non-negative numbers summing to 1")
        return self

    @property
    def num_scenes(self) -> int:
        return len(self.variants) * self.scenes_per_variant

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ScenePlan:
    index: int  # the episode index
    variant: str
    split: str


def scene_plans(cfg: PBPoseConfig) -> list[ScenePlan]:
    """Scene ``i`` shows variant ``variants[i % n]``. Splits are drawn per variant from ``seed`` alone
    (a seeded permutation of that variant's scenes cut at ``split_fractions``), so every split holds every
    variant in the same shares and all views of one bag state share a split (no state leaks across)."""
    cfg.validate()
    n_var = len(cfg.variants)
    split_of: dict[int, str] = {}
    for k, variant in enumerate(cfg.variants):
        idx = np.arange(k, cfg.num_scenes, n_var)
        perm = np.random.default_rng([cfg.seed, 7919, VARIANT_NAMES.index(variant)]).permutation(idx)
        n_train = int(round(cfg.split_fractions[0] * len(idx)))
        n_val = int(round(cfg.split_fractions[1] * len(idx)))
        for j, i in enumerate(perm):
            split_of[int(i)] = "train" if j < n_train else "val" if j < n_train + n_val else "test"
    return [ScenePlan(i, cfg.variants[i % n_var], split_of[i]) for i in range(cfg.num_scenes)]


def split_episodes(plans: list[ScenePlan]) -> dict[str, list[int]]:
    """Episode lists of the standard splits and of the held-out-``grey`` protocol: ``*_no_grey`` hold the
    other bags only (train on ``train_no_grey``), ``grey`` holds every grey scene (never trained on)."""
    out: dict[str, list[int]] = {s: [p.index for p in plans if p.split == s] for s in SPLITS}
    for s in SPLITS:
        out[f"{s}_no_grey"] = [p.index for p in plans if p.split == s and p.variant != "grey"]
    out["grey"] = [p.index for p in plans if p.variant == "grey"]
    return out


# ------------------------------------------------------------------------------------------ geometry
def look_at_quat(pos: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) at ``pos`` looking at ``target``, rolled by ``roll`` rad."""
    import mujoco

    xy = rig.look_at_xyaxes(pos, target)
    x, y = xy[:3], xy[3:]
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    mat = np.stack([x, y, np.cross(x, y)], axis=1)  # columns: camera axes in the world
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return q


def mirror_permutations(points: np.ndarray) -> dict[str, np.ndarray]:
    """Vertex permutations of the rest mesh under its symmetries (``SYMMETRIES``): vertex ``i`` maps to
    the vertex at its mirror image (x -> -x: left-right, y -> -y: front-back layer)."""

    def match(q: np.ndarray) -> np.ndarray:
        d = np.linalg.norm(q[:, None, :] - points[None, :, :], axis=2)
        j = d.argmin(axis=1)
        if d[np.arange(len(q)), j].max() > 1e-6:
            raise ValueError("bag mesh is not mirror-symmetric: PBPose's canonical labels need it to be")
        return j

    px = match(points * [-1.0, 1.0, 1.0])
    py = match(points * [1.0, -1.0, 1.0])
    ident = np.arange(len(points))
    return {"identity": ident, "left_right": px, "front_back": py, "both": px[py]}


def canonical_keypoint_vertices(
    vertices: np.ndarray, keypoint_vertex: np.ndarray, perms: dict[str, np.ndarray], cal: Any
) -> tuple[np.ndarray, int]:
    """The view-canonical keypoint vertices (see the module docstring) and the ``SYMMETRIES`` index used.

    Front/back: the film layer nearer the camera (mean camera depth of the front layer's own vertices
    against their mirror images) is the front. Left/right: the side whose ring, side point and bottom
    corner project further left is the left."""
    front = np.flatnonzero(perms["front_back"] != np.arange(len(vertices)))
    front = front[front < perms["front_back"][front]]  # one vertex of each front/back pair
    zc = cal.world_to_camera(vertices)[:, 2]
    flip_fb = zc[perms["front_back"][front]].mean() < zc[front].mean()
    kv = perms["front_back"][keypoint_vertex] if flip_fb else keypoint_vertex
    uv, _ = cal.project(vertices[kv])
    u = np.nan_to_num(uv[:, 0], nan=0.0)
    flip_lr = u[list(_LEFT_GROUP)].mean() > u[list(_RIGHT_GROUP)].mean()
    if flip_lr:
        kv = perms["left_right"][kv]
    return kv, int(flip_lr) + 2 * int(flip_fb)


def project_keypoints(points: np.ndarray, cal: Any, depth: np.ndarray) -> np.ndarray:
    """(N, 3) float32: pixel x, y and COCO visibility (2 seen, 1 hidden inside the image, 0 outside),
    by the same depth test as ``BagWorld.keypoints_2d``."""
    uv, z = cal.project(points)
    out = np.zeros((len(points), 3), dtype=np.float32)
    out[:, :2] = np.nan_to_num(uv, nan=-1.0)
    inside = cal.in_image(uv) & (z > 0)
    for i in np.flatnonzero(inside):
        u, v = int(uv[i, 0]), int(uv[i, 1])
        out[i, 2] = VISIBLE if z[i] <= depth[v, u] + DEPTH_TOLERANCE else OCCLUDED
    return out


def bbox_from(keypoints: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """COCO box (x, y, width, height) float32: the bag mask's box joined with the keypoints inside the
    image (a ring can be hidden behind the filler, the mask alone would cut it), clipped to the image."""
    h, w = mask.shape
    xs, ys = [], []
    if mask.any():
        rows, cols = np.nonzero(mask)
        xs += [cols.min(), cols.max() + 1]
        ys += [rows.min(), rows.max() + 1]
    inside = keypoints[:, 2] > 0
    xs += list(keypoints[inside, 0])
    ys += list(keypoints[inside, 1])
    if not xs:
        return np.zeros(4, dtype=np.float32)
    x0, x1 = np.clip([min(xs), max(xs)], 0, w)
    y0, y1 = np.clip([min(ys), max(ys)], 0, h)
    return np.array([x0, y0, x1 - x0, y1 - y0], dtype=np.float32)


# --------------------------------------------------------------------------------------- appearance
def _colour(rng: np.random.Generator) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(20, 180), rng.uniform(60, 235)]]], dtype=np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def table_texture(kind: str, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 table-top texture of one ``BACKGROUNDS`` kind with random colours."""
    h, w = size
    a, b = _colour(rng), _colour(rng)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == "wood":
        low = cv2.resize(rng.random((6, 6)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        grain = 0.5 + 0.5 * np.sin(2 * np.pi * (yy / rng.uniform(12, 40) + 2.5 * low))
        t = (0.85 + 0.3 * grain)[..., None] * a
    elif kind == "plain":
        t = np.broadcast_to(a, (h, w, 3)).copy()
    elif kind == "checker":
        sq = int(rng.choice([32, 64, 128]))
        on = ((xx // sq + yy // sq) % 2)[..., None]
        t = on * a + (1 - on) * b
    elif kind == "blotches":
        low = cv2.resize(rng.random((8, 8)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        m = np.clip(low, 0, 1)[..., None]
        t = m * a + (1 - m) * b
    elif kind == "stripes":
        period = rng.uniform(20, 90)
        coord = xx if rng.random() < 0.5 else yy
        on = ((coord // (period / 2)) % 2)[..., None]
        t = on * a + (1 - on) * b
    else:
        raise ValueError(f"unknown background kind {kind!r}; known: {BACKGROUNDS}")
    t = t * (1 + rng.normal(0, 0.03, (h, w, 1)))  # a little grain on every kind
    return np.clip(t, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------- generator
class SceneGenerator:
    """Renders the frames of one scene at a time; keeps one ``BagWorld`` per (variant, filler).

    A scene's frames depend only on ``(cfg.seed, plan.index)``: ``reset`` starts every physics state
    afresh and every appearance setting is rewritten for every scene and view, so the worlds may be
    reused in any order (and in any worker process)."""

    def __init__(self, cfg: PBPoseConfig):
        self.cfg = cfg.validate()
        self._worlds: dict[tuple[str, str], Any] = {}
        self._perms: dict[tuple[str, str], dict[str, np.ndarray]] = {}

    def world(self, variant: str, filler: str) -> Any:
        from iim_lerobot.sim.world import BagWorld

        key = (variant, filler)
        if key not in self._worlds:
            params = replace(VARIANTS[variant], fillers=(FILLERS[filler],))
            w = BagWorld(params, side_views=1, side_size=tuple(self.cfg.image_size))
            self._worlds[key] = w
            self._perms[key] = mirror_permutations(w.mesh.points)
        return self._worlds[key]

    def close(self) -> None:
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()

    # -------------------------------------------------------------- one scene
    def scene(self, plan: ScenePlan) -> list[dict[str, np.ndarray]]:
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, plan.index])
        filler = str(rng.choice(list(cfg.fillers)))
        w = self.world(plan.variant, filler)
        want_upright = bool(rng.random() < cfg.p_standing)
        want_air = want_upright and bool(rng.random() < cfg.p_in_air)
        # Adjusting draws from a stream of its own, so that p_adjusted = 0 gives the scenes made before it
        adj_rng = np.random.default_rng([cfg.seed, plan.index, 1])
        adjust_steps = 0
        if not want_upright and adj_rng.random() < cfg.p_adjusted:
            adjust_steps = int(adj_rng.integers(1, cfg.max_adjust_steps + 1))
            want_air = bool(adj_rng.random() < cfg.p_in_air)
        perms = self._perms[(plan.variant, filler)]
        knot, steps_run = self._make_state(w, rng, want_upright, want_air, adjust_steps)
        placement = self._placement(w, knot)
        background = self._set_background(w, rng)
        const = {
            "label.variant": VARIANT_NAMES.index(plan.variant),
            "label.filler": FILLER_NAMES.index(filler),
            "label.placement": placement,
            "label.knot_state": knot,
            "label.background": background,
            "label.split": SPLITS.index(plan.split),
            "label.scene": plan.index,
            "label.adjust_steps": steps_run,
        }
        frames = []
        for _ in range(cfg.views_per_scene):
            frame = self._view(w, perms, rng)
            for k, v in const.items():
                frame[k] = np.array([v], dtype=np.int64)
            frames.append(frame)
        return frames

    def _make_state(
        self, w: Any, rng: np.random.Generator, upright: bool, air: bool, adjust_steps: int = 0
    ) -> tuple[int, int]:
        """Reset (retrying seeds drawn from ``rng`` while the world reports a failure), optionally adjust
        (at most ``adjust_steps`` expert steps), optionally lift. Returns the knot state and the number of
        expert pick-and-place steps executed."""
        from iim_lerobot.expert import expert_adjust
        from iim_lerobot.geometry.planes import ring_aim_point
        from iim_lerobot.sim.rings import ring_geometry

        for _ in range(8):
            physics_seed = int(rng.integers(2**31 - 1))
            w.reset(physics_seed, pose="upright" if upright else "drop")
            if not w.health.ok:
                continue
            if adjust_steps:
                done, end = expert_adjust(w, adjust_steps)
                if not w.health.ok:
                    continue
                if air and end is not None:
                    info = w.insert_and_lift(end.rings())
                    if not (info["success"] and w.health.ok):
                        continue  # a failed lift leaves a half-moved bag: draw this scene's state again
                    return KNOT_STATES.index("initial_stage"), done
                return KNOT_STATES.index("untied"), done
            if air and w.standing_pose()[0]:
                v = w.vertices
                rings = ring_geometry(v, w.mesh)
                kp = v[w.mesh.keypoint_vertex]
                aims = {h: ring_aim_point(kp[list(RINGS[h])], rings[h])[0] for h in rings}
                info = w.insert_and_lift({h: (aims[h], -rings[h]["normal"]) for h in rings})
                if info["success"] and w.health.ok:
                    return KNOT_STATES.index("initial_stage"), 0
                # a failed lift leaves a half-moved bag: start this scene's state over, on the table
                w.reset(physics_seed, pose="upright")
                if not w.health.ok:
                    continue
            return KNOT_STATES.index("untied"), 0
        raise RuntimeError(
            f"bag world kept failing to reset ({w.health.notes[-3:]}); last seed {physics_seed}"
        )

    @staticmethod
    def _placement(w: Any, knot: int) -> int:
        """Labelled from the simulated geometry, not from the reset asked for: a drop can land standing,
        a light filler can fail to hold a bag up. Standing = the first two tests of ``standing_pose``."""
        if knot == KNOT_STATES.index("initial_stage"):
            return PLACEMENTS.index("in_air")
        v = w.vertices
        bottom_z = float(v[w.mesh.bottom, 2].mean())
        mouth_z = float(v[w.mesh.keypoint_vertex[KEYPOINT_INDEX["mouth_centre"]], 2])
        standing = bottom_z <= 0.06 and mouth_z - bottom_z >= 0.08
        return PLACEMENTS.index("standing" if standing else "lying")

    @staticmethod
    def _set_background(w: Any, rng: np.random.Generator) -> int:
        import mujoco

        m = w.model
        kind = int(rng.integers(len(BACKGROUNDS)))
        tid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, "table")
        mid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "table")
        th, tw, nc = int(m.tex_height[tid]), int(m.tex_width[tid]), int(m.tex_nchannel[tid])
        tex = table_texture(BACKGROUNDS[kind], (th, tw), rng)
        adr = int(m.tex_adr[tid])
        m.tex_data[adr : adr + th * tw * nc] = tex[..., :nc].reshape(-1)
        m.mat_texrepeat[mid] = rng.uniform(1.0, 3.0, 2)
        m.mat_specular[mid] = rng.uniform(0.0, 0.5)
        # Textures are uploaded to the GL context when a renderer is made: drop the world's renderers.
        w.close()
        return kind

    def _view(self, w: Any, perms: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
        import mujoco

        m, d = w.model, w.data
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        kp3 = w.keypoints_3d()
        centre = 0.5 * (kp3.min(axis=0) + kp3.max(axis=0))
        verts = w.vertices
        for _ in range(30):
            az = rng.uniform(0.0, 360.0)
            el = rng.uniform(8.0, 70.0)
            dist = rng.uniform(0.45, 0.85)
            fovy = rng.uniform(45.0, 62.0)
            roll = rng.uniform(-10.0, 10.0)
            # Mostly aimed at the bag, sometimes at the rig's fixed target, as the real side views are.
            target = centre + rng.normal(0.0, 0.03, 3) if rng.random() < 0.75 else rig.SIDE_TARGET.copy()
            a, e = np.radians(az), np.radians(el)
            pos = target + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            pos[2] = max(pos[2], 0.04)
            m.cam_pos[cid] = pos
            m.cam_quat[cid] = look_at_quat(pos, target, np.radians(roll))
            m.cam_fovy[cid] = fovy
            mujoco.mj_camlight(m, d)
            cal = w.calibration(CAMERA)
            kv, sym = canonical_keypoint_vertices(verts, w.mesh.keypoint_vertex, perms, cal)
            uv, z = cal.project(verts[kv])
            if int((cal.in_image(uv) & (z > 0)).sum()) >= MIN_KEYPOINTS_IN_VIEW:
                break
        illum = self._set_lights(w, rng, target)
        rgb = w.render(CAMERA)
        depth = w.render(CAMERA, "depth")
        mask = w.bag_mask(CAMERA)
        kp = project_keypoints(verts[kv], cal, depth)
        kp_mesh = project_keypoints(kp3, cal, depth)
        K, T = cal.K, cal.T_world_camera
        camera = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], T[:3, :].reshape(-1)])
        return {
            "observation.image": rgb,
            "observation.keypoints": kp,
            "observation.bbox": bbox_from(kp, mask),
            "label.keypoints_mesh": kp_mesh,
            "label.symmetry": np.array([sym], dtype=np.int64),
            "label.area": np.array([float(mask.sum())], dtype=np.float32),
            "label.illumination": illum,
            "label.view": np.array([az, el, dist, fovy, roll], dtype=np.float32),
            "label.camera": camera.astype(np.float32),
        }

    @staticmethod
    def _set_lights(w: Any, rng: np.random.Generator, target: np.ndarray) -> np.ndarray:
        import mujoco

        m, d = w.model, w.data
        tint = np.clip(1.0 + rng.normal(0.0, 0.08, 3), 0.8, 1.2)  # warm / cool light
        diffuse = rng.uniform(0.05, 0.8)
        el, az = rng.uniform(35.0, 90.0), rng.uniform(0.0, 360.0)
        e, a = np.radians(el), np.radians(az)
        direction = -np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        m.light_diffuse[0] = np.clip(diffuse * tint, 0, 1)
        m.light_dir[0] = direction
        m.light_pos[0] = target - 1.6 * direction
        amb, head = rng.uniform(0.1, 0.55), rng.uniform(0.1, 0.6)
        m.vis.headlight.ambient[:] = amb
        m.vis.headlight.diffuse[:] = head
        mujoco.mj_camlight(m, d)
        return np.array([diffuse, amb, head, el, az], dtype=np.float32)


# ------------------------------------------------------------------------------------------ dataset
def dataset_features(cfg: PBPoseConfig) -> dict[str, dict]:
    """LeRobot features of PBPose (documented in ``datasets/pbpose.md``)."""
    h, w = cfg.image_size
    kp_names = {"keypoints": list(KEYPOINT_NAMES), "values": ["x", "y", "visibility"]}

    def label(names: list[str] | tuple[str, ...]) -> dict:
        return {"dtype": "int64", "shape": (1,), "names": {"categories": list(names)}}

    def floats(names: tuple[str, ...]) -> dict:
        return {"dtype": "float32", "shape": (len(names),), "names": list(names)}

    return {
        "observation.image": {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "observation.keypoints": {"dtype": "float32", "shape": (NUM_KEYPOINTS, 3), "names": kp_names},
        "observation.bbox": floats(("x", "y", "width", "height")),
        "label.keypoints_mesh": {"dtype": "float32", "shape": (NUM_KEYPOINTS, 3), "names": kp_names},
        "label.symmetry": label(SYMMETRIES),
        "label.variant": label(VARIANT_NAMES),
        "label.filler": label(FILLER_NAMES),
        "label.placement": label(PLACEMENTS),
        "label.knot_state": label(KNOT_STATES),
        "label.background": label(BACKGROUNDS),
        "label.split": label(SPLITS),
        "label.scene": {"dtype": "int64", "shape": (1,), "names": None},
        "label.adjust_steps": {"dtype": "int64", "shape": (1,), "names": None},
        "label.area": floats(("mask_pixels",)),
        "label.illumination": floats(ILLUMINATION_NAMES),
        "label.view": floats(VIEW_NAMES),
        "label.camera": floats(CAMERA_NAMES),
    }


_WORKER_GEN: SceneGenerator | None = None


def _worker_scene(args: tuple[dict, ScenePlan]) -> list[dict[str, np.ndarray]]:
    global _WORKER_GEN
    cfg_dict, plan = args
    if _WORKER_GEN is None:
        cfg = PBPoseConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_dict.items()})
        _WORKER_GEN = SceneGenerator(cfg)
    return _WORKER_GEN.scene(plan)


def iter_scenes(cfg: PBPoseConfig, plans: list[ScenePlan], workers: int = 1) -> Iterator[list[dict]]:
    """Frames of each scene, in plan order; ``workers`` > 1 renders scenes in spawned processes (one
    thread each). The output does not depend on ``workers``."""
    if workers <= 1:
        gen = SceneGenerator(cfg)
        try:
            for p in plans:
                yield gen.scene(p)
        finally:
            gen.close()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    env = {"OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    os.environ.update(env)  # inherited by the spawned workers
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        yield from ex.map(_worker_scene, [(cfg.to_dict(), p) for p in plans])


def write_dataset(
    cfg: PBPoseConfig,
    repo_id: str,
    root: str | Path,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Generate PBPose into a new LeRobot dataset at ``root`` (which must not exist yet); returns root.

    One episode per scene, one frame per view, PNG images; ``meta/pbpose.json`` records the config, the
    label vocabularies and the split episode lists (``split_episodes``)."""
    import time

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cfg.validate()
    root = Path(root)
    plans = scene_plans(cfg)
    ds = LeRobotDataset.create(
        repo_id,
        fps=1,
        features=dataset_features(cfg),
        root=root,
        robot_type=None,
        use_videos=False,
        image_writer_threads=2,
    )
    counts: dict[str, dict[str, int]] = {}
    t0 = time.perf_counter()
    try:
        for plan, frames in zip(plans, iter_scenes(cfg, plans, workers), strict=True):
            for f in frames:
                ds.add_frame({**f, "task": TASK})
            ds.save_episode()
            for key, names in (
                ("placement", PLACEMENTS),
                ("knot_state", KNOT_STATES),
                ("filler", FILLER_NAMES),
            ):
                c = counts.setdefault(key, {})
                name = names[int(frames[0][f"label.{key}"][0])]
                c[name] = c.get(name, 0) + 1
            if frames[0]["label.adjust_steps"][0] > 0:
                c = counts.setdefault("adjusted", {})
                name = PLACEMENTS[int(frames[0]["label.placement"][0])]
                c[name] = c.get(name, 0) + 1
            if progress:
                done = plan.index + 1
                el = time.perf_counter() - t0
                print(
                    f"scene {done}/{len(plans)} ({plan.variant}, {plan.split}) {el:.0f}s elapsed, "
                    f"~{el / done * (len(plans) - done):.0f}s left",
                    flush=True,
                )
    finally:
        ds.finalize()
    meta = {
        "config": cfg.to_dict(),
        "task": TASK,
        "keypoints": list(KEYPOINT_NAMES),
        "skeleton": [list(e) for e in EDGES],
        "vocabularies": {
            "variant": list(VARIANT_NAMES),
            "filler": list(FILLER_NAMES),
            "placement": list(PLACEMENTS),
            "knot_state": list(KNOT_STATES),
            "background": list(BACKGROUNDS),
            "split": list(SPLITS),
            "symmetry": list(SYMMETRIES),
        },
        "scene_counts": counts,
        "splits": split_episodes(plans),
        "generation_wall_s": round(time.perf_counter() - t0, 1),
    }
    (root / SIDECAR).write_text(json.dumps(meta, indent=1))
    return root


def read_sidecar(root: str | Path) -> dict:
    p = Path(root) / SIDECAR
    if not p.is_file():
        raise FileNotFoundError(f"{p} not found: {root} is not a PBPose dataset made by iim-make-pbpose")
    return json.loads(p.read_text())


@dataclass
class PBPoseArrays:
    """A PBPose split in memory: what evaluation and the in-process training loop read."""

    images: np.ndarray  # (N, H, W, 3) uint8
    keypoints: np.ndarray  # (N, 19, 3) float32, x y visibility
    bbox: np.ndarray  # (N, 4) float32 xywh
    labels: dict[str, np.ndarray] = field(default_factory=dict)  # label.* -> (N,) or (N, k)
    episodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.images)

    def subset(self, idx: np.ndarray) -> PBPoseArrays:
        return PBPoseArrays(
            self.images[idx],
            self.keypoints[idx],
            self.bbox[idx],
            {k: v[idx] for k, v in self.labels.items()},
            self.episodes[idx],
        )


def load_arrays(
    root: str | Path, episodes: list[int] | None = None, repo_id: str = "local/pbpose"
) -> PBPoseArrays:
    """Every frame of the given episodes (all when None) as numpy arrays, images decoded once."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=Path(root), episodes=episodes)
    hf = ds.hf_dataset.with_format(None)  # raw columns: PIL images, lists
    images = np.stack([np.asarray(im.convert("RGB"), dtype=np.uint8) for im in hf["observation.image"]])
    kp = np.asarray(hf["observation.keypoints"], dtype=np.float32).reshape(len(images), NUM_KEYPOINTS, 3)
    bbox = np.asarray(hf["observation.bbox"], dtype=np.float32).reshape(len(images), 4)
    labels = {}
    for k in hf.column_names:
        if k.startswith("label."):
            a = np.asarray(hf[k])
            labels[k] = a.reshape(len(images), -1) if a.ndim > 1 and a.shape[1:] != (1,) else a.reshape(-1)
    labels["label.keypoints_mesh"] = labels["label.keypoints_mesh"].reshape(len(images), NUM_KEYPOINTS, 3)
    ep = np.asarray(hf["episode_index"], dtype=np.int64).reshape(-1)
    return PBPoseArrays(images, kp, bbox, labels, ep)
