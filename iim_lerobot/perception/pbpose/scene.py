"""PBPose's scene generator: bag states, table textures, random views and lights, rendered and labelled."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import cv2
import numpy as np

from iim_lerobot.perception.pbpose.config import (
    BACKGROUNDS,
    CAMERA,
    FILLER_NAMES,
    FILLERS,
    KNOT_STATES,
    MIN_KEYPOINTS_IN_VIEW,
    PLACEMENTS,
    RIG_VIEW_JITTER_M,
    SPLITS,
    VARIANT_NAMES,
    PBPoseConfig,
    ScenePlan,
)
from iim_lerobot.perception.pbpose.labels import (
    bbox_from,
    canonical_keypoint_vertices,
    look_at_quat,
    mirror_permutations,
    project_keypoints,
)
from iim_lerobot.sim.variants import VARIANTS
from iim_lerobot.task import cameras as rig
from iim_lerobot.task.primitives import MAX_GRASPS
from iim_lerobot.task.skeleton import KEYPOINT_INDEX, RINGS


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


def state_of_view(view: int, views: int, states: int) -> int:
    """Which of a scene's ``states`` its ``view``-th of ``views`` frames shows: contiguous, even blocks in
    order, the last state always shown (with fewer views than states, the earliest are left out)."""
    return max(0, -(-(view + 1) * states // views) - 1)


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
        """The ``views_per_scene`` frames of one scene. A scene shows every bag state it passes through: the
        drop, the state after each expert step of an adjusted scene (its last is the state the end step
        sees), the lifted one; its views are spread evenly over them, the last state always seen
        (``state_of_view``). Physics is nine tenths of the cost of a frame, so the intermediate states of
        an adjusted scene are kept rather than simulated again as scenes of their own."""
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
            if cfg.adjust_to_end:  # the whole task fails at its MAX_GRASPS-th grasp: the end comes before
                adjust_steps = MAX_GRASPS - 1
            want_air = bool(adj_rng.random() < cfg.p_in_air)
        # Rig views draw from a stream of their own too: p_rig_view = 0 leaves the random views as they were
        rig_rng = np.random.default_rng([cfg.seed, plan.index, 2])
        perms = self._perms[(plan.variant, filler)]
        states = self._make_states(w, rng, want_upright, want_air, adjust_steps)
        background = self._set_background(w, rng)
        const = {
            "label.variant": VARIANT_NAMES.index(plan.variant),
            "label.filler": FILLER_NAMES.index(filler),
            "label.background": background,
            "label.split": SPLITS.index(plan.split),
            "label.scene": plan.index,
        }
        frames: list[dict[str, np.ndarray]] = []
        shown = -1
        for view in range(cfg.views_per_scene):
            j = state_of_view(view, cfg.views_per_scene, len(states))
            snap, knot, steps = states[j]
            if j != shown:
                w.restore(snap)
                per_state = {
                    "label.placement": self._placement(w, knot),
                    "label.knot_state": knot,
                    "label.adjust_steps": steps,
                }
                shown = j
            frame = self._view(w, perms, rng, rig_rng)
            for k, v in {**const, **per_state}.items():
                frame[k] = np.array([v], dtype=np.int64)
            frames.append(frame)
        return frames

    def _make_states(
        self, w: Any, rng: np.random.Generator, upright: bool, air: bool, adjust_steps: int = 0
    ) -> list[tuple[Any, int, int]]:
        """Reset (retrying seeds drawn from ``rng`` while the drop itself fails), optionally adjust (at most
        ``adjust_steps`` expert steps), optionally lift. Returns the healthy states passed through, in
        order, as (``WorldSnapshot``, knot state, expert pick-and-place steps run so far)."""
        from iim_lerobot.expert import expert_adjust
        from iim_lerobot.geometry.planes import ring_aim_point
        from iim_lerobot.sim.rings import ring_geometry

        untied, lifted = KNOT_STATES.index("untied"), KNOT_STATES.index("initial_stage")
        for _ in range(8):
            physics_seed = int(rng.integers(2**31 - 1))
            w.reset(physics_seed, pose="upright" if upright else "drop")
            if not w.health.ok:
                continue
            states = [(w.snapshot(), untied, 0)]
            if adjust_steps:
                # Only healthy states are kept (on_step runs after a healthy step): a step that tips the
                # filler out or blows up ends the scene at the state before it, and a failed lift leaves
                # the standing state the last one, rather than simulating the whole scene again.
                done, end = expert_adjust(
                    w, adjust_steps, on_step=lambda k, states=states: states.append((w.snapshot(), untied, k))
                )
                if air and end is not None and w.health.ok:
                    info = w.insert_and_lift(end.rings())
                    if info["success"] and w.health.ok:
                        states.append((w.snapshot(), lifted, done))
                return states
            if air and w.standing_pose()[0]:
                v = w.vertices
                rings = ring_geometry(v, w.mesh)
                kp = v[w.mesh.keypoint_vertex]
                aims = {h: ring_aim_point(kp[list(RINGS[h])], rings[h])[0] for h in rings}
                info = w.insert_and_lift({h: (aims[h], -rings[h]["normal"]) for h in rings})
                if info["success"] and w.health.ok:
                    states.append((w.snapshot(), lifted, 0))
            return states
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

    def _view(
        self, w: Any, perms: dict[str, np.ndarray], rng: np.random.Generator, rig_rng: np.random.Generator
    ) -> dict[str, np.ndarray]:
        import mujoco

        m, d = w.model, w.data
        cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        kp3 = w.keypoints_3d()
        centre = 0.5 * (kp3.min(axis=0) + kp3.max(axis=0))
        verts = w.vertices
        rig_view = self.cfg.p_rig_view > 0 and rig_rng.random() < self.cfg.p_rig_view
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
            if rig_view:  # one of the loop's own side cameras, a little off its calibrated pose
                poses = rig.side_view_positions()
                target = rig.SIDE_TARGET + rig_rng.normal(0.0, RIG_VIEW_JITTER_M, 3)
                pos = poses[rig_rng.integers(len(poses))] + rig_rng.normal(0.0, RIG_VIEW_JITTER_M, 3)
                fovy, roll = rig.SIDE_FOVY_DEG, 0.0
                off = pos - target
                dist = float(np.linalg.norm(off))
                az = float(np.degrees(np.arctan2(off[1], off[0])) % 360.0)
                el = float(np.degrees(np.arcsin(off[2] / dist)))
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
