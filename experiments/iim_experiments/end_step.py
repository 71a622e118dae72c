"""``iim-benchmark end-step``: the learned end step where it matters, at the states the expert ends in.

The paper's end step (f on the side views -> one labelling across views -> triangulated skeleton -> TLS ring
planes -> insert and lift, ``modeling_iim.plan_end_step``) is the stage at which every learned row of Table 1
fails in simulation. This measures it apart from the rest of the loop: for each seed the expert adjusts a
drop until it declares the end (adjust task), the world is snapshotted, and from that one state

* the detector's end step is planned (``plan_end_step``, what ``IIMPolicy`` runs under ``lerobot-eval``)
  and executed, once per insertion normal asked for;
* the same end step from the exact 3-D keypoints is executed as the reference (what a perfect detector
  would lift; with the first skeleton-only normal asked for, TLS when only ``sightline`` is);

and the skeleton's error is printed as the mean distance to the true keypoints under the best of the bag's
four mirror labellings (a front/back or left/right swap is not an error the end step cares about).

The world's insert-and-lift does not model the arms. With ``--robot`` each plan is also sent, from the
same state and the ready pose, through the sim ``dual_kinova`` robot with ``reach_fallbacks`` on
(``robot_end_step``): whether the arms executed it as sent, through which fallback, or refused it, and
whether the bag then lifted.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402


def labelled_distances(points: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-keypoint distances of a (19, D) skeleton to the true one (in their unit: 3-D points or pixels)
    under the best of the four mirror labellings (the one with the smallest mean over the finite points; a
    front/back or left/right swap is not an error the end step cares about). Non-finite points stay inf."""
    from iim_lerobot.task.skeleton import SYMMETRY_NAMES, SYMMETRY_PERMUTATIONS

    best, best_mean = np.full(len(points), np.inf), np.inf
    for name in SYMMETRY_NAMES:
        d = np.linalg.norm(points - truth[list(SYMMETRY_PERMUTATIONS[name])], axis=1)
        finite = d[np.isfinite(d)]
        if finite.size and finite.mean() < best_mean:
            best, best_mean = np.where(np.isfinite(d), d, np.inf), float(finite.mean())
    return best


def skeleton_error_mm(points: np.ndarray, truth: np.ndarray) -> float:
    """Mean distance (mm) of a (19, 3) skeleton to the true one under the best mirror labelling; keypoints
    the triangulation left non-finite are skipped (inf when none is finite)."""
    d = labelled_distances(points, truth)
    d = d[np.isfinite(d)]
    return float(d.mean()) * 1000.0 if d.size else np.inf


def ring_point_error_mm(points: np.ndarray, truth: np.ndarray) -> float:
    """Median distance (mm) of the 12 ring points to the true ones, in the skeleton's best mirror labelling
    (a ring point the triangulation lost counts as infinitely far)."""
    from iim_lerobot.task.skeleton import LEFT_RING, RIGHT_RING

    return float(np.median(labelled_distances(points, truth)[[*LEFT_RING, *RIGHT_RING]])) * 1000.0


def ring_errors(plan: dict, exact: dict) -> tuple[float, float]:
    """A plan's rings against the plan from the exact keypoints: (the farther ring centre's distance in mm,
    the larger angle between insertion directions in degrees), the rings paired by whichever of the two arm
    assignments has the nearer centres (which arm takes which ring is a labelling, not an error)."""
    arms = sorted(plan)
    best = (np.inf, np.inf, np.inf)
    for pairing in (arms, arms[::-1]):
        pairs = list(zip(arms, pairing, strict=True))
        d = [float(np.linalg.norm(plan[a][0] - exact[b][0])) for a, b in pairs]
        unit = [
            (plan[a][1] / np.linalg.norm(plan[a][1]), exact[b][1] / np.linalg.norm(exact[b][1]))
            for a, b in pairs
        ]
        angle = [float(np.degrees(np.arccos(np.clip(np.dot(u, v), -1.0, 1.0)))) for u, v in unit]
        if sum(d) < best[0]:
            best = (sum(d), 1000.0 * max(d), max(angle))
    return best[1], best[2]


def sim_robot(variant: str) -> Any:
    """A connected sim ``dual_kinova`` that tries its reach fallbacks and ends the episode on a refusal
    (small images: only its checks and its world are used)."""
    from lerobot_robot_dual_kinova import DualKinova, DualKinovaConfig, SimBackendConfig

    small = {f"{k}_{d}": v for k in ("top", "side", "wrist") for d, v in (("height", 48), ("width", 64))}
    robot = DualKinova(DualKinovaConfig(id=f"end_step_{variant}", backend=SimBackendConfig(bag=variant),
                                        reach_fallbacks=True, on_refusal="end_episode", side_views=3,
                                        **small))  # fmt: skip
    robot.connect()
    return robot


def robot_end_step(robot: Any, snapshot: Any, vec: np.ndarray) -> tuple[str, bool]:
    """(how the arms took the end step: ``as sent``, the fallback's label or ``refused: <reason>``; did the
    bag lift) for ``vec`` sent from ``snapshot`` and the ready pose through ``robot.send_action``."""
    from iim_lerobot.task.actions import ACTION_NAMES

    robot.restore_world(snapshot)
    out = robot.send_action({k: float(vec[i]) for i, k in enumerate(ACTION_NAMES)})
    if "refused" in out:
        return f"refused: {out['refused']}", False
    lifted = bool((out["result"].get("insert_and_lift") or {}).get("success"))
    return out.get("fallback", "as sent"), lifted


def view_errors_px(xy: np.ndarray, exact: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Per view, the mean pixel distance of detections (h, 19, 2) to the exact keypoints (h, 19, 3) of
    the bag's own labelling, under the view's best mirror relabelling (PBPose's labels are view-canonical:
    left is the image's left, front the layer facing the camera), over the keypoints inside the image of
    ``size`` (height, width), seen or hidden."""
    out = np.full(len(xy), np.nan)
    for v in range(len(xy)):
        u, w = exact[v, :, 0], exact[v, :, 1]
        inside = (u >= 0) & (u < size[1]) & (w >= 0) & (w < size[0])
        d = labelled_distances(xy[v], np.where(inside[:, None], exact[v, :, :2], np.nan))
        if np.isfinite(d).any():
            out[v] = float(d[np.isfinite(d)].mean())
    return out


def noisy_detections(exact: np.ndarray, sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """Exact 2-D keypoints (h, 19, 3) as a detector of ``sigma_px`` Gaussian error per coordinate would
    give them: each view relabelled by a random mirror symmetry (as f's view-canonical labels are), every
    keypoint with confidence 1 (f also predicts the occluded ones)."""
    from iim_lerobot.task.skeleton import SYMMETRY_NAMES, SYMMETRY_PERMUTATIONS

    out = np.empty_like(exact)
    for v in range(len(exact)):
        perm = list(SYMMETRY_PERMUTATIONS[SYMMETRY_NAMES[rng.integers(len(SYMMETRY_NAMES))]])
        out[v, :, :2] = exact[v, perm, :2] + rng.normal(0.0, sigma_px, (exact.shape[1], 2))
    out[..., 2] = 1.0
    return out


def measure(
    detector: Any,
    variant: str,
    seeds: range,
    normals: tuple[str, ...] = ("tls",),
    robot: Any = None,
    pixel_noise: tuple[float, ...] = (),
) -> list[dict[str, Any]]:
    """One record per end state: whether the end step from the detector's skeleton lifted the bag (per
    insertion normal), whether it lifted from the exact keypoints, the skeleton's error and each plan's
    reason. ``detector`` is an ``IIMKeypointPolicy`` (f); the end step is the ``iim`` policy's own
    (``modeling_iim.plan_end_step``) on the simulated rig's calibrations. With ``robot`` (``sim_robot``) each
    plan also goes through the arms (``robot_<normal>``, ``robot_lifted_<normal>``). f's own 2-D error in
    the side views is ``f_view_error_px`` (median over views, ``view_errors_px``). With ``pixel_noise``
    the same end step (first normal) also runs from the exact 2-D keypoints plus that much Gaussian error
    (``noisy_detections``): the ring error and lift a detector of that 2-D precision would give
    (``noise_<sigma>_ring_point_error_mm``, ``noise_<sigma>_lifted``)."""
    import torch
    from lerobot_policy_iim.iim.modeling_iim import plan_end_step

    from iim_experiments.world_figures import expert_end_states
    from iim_lerobot.planning.insertion import SKELETON_NORMALS, end_action_from_skeleton
    from iim_lerobot.task.actions import decode
    from iim_lerobot.task.cameras import side_calibrations, side_view_names

    records = []
    for seed, env, obs in tqdm(expert_end_states(variant, seeds), total=len(seeds), desc=f"end {variant}"):
        w = env.world
        snap, truth = w.snapshot(), w.keypoints_3d()
        names = side_view_names(w.side_views)
        images = np.stack([obs["pixels"][n] for n in names])  # (h, H, W, 3) uint8
        views = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
        with torch.no_grad():
            xy, conf = detector.predict_keypoints(views)
        keypoints = torch.cat([xy, conf[..., None]], dim=-1).numpy()
        cams = side_calibrations(tuple(images.shape[1:3]), len(names))
        cals = [cams[n] for n in names]
        rec: dict[str, Any] = {"bag": variant, "seed": seed}
        exact_2d = np.stack([w.keypoints_2d(n) for n in names])  # (h, 19, 3), the bag's own labelling
        f_px = view_errors_px(keypoints[..., :2], exact_2d, tuple(images.shape[1:3]))
        rec["f_view_error_px"] = round(float(np.nanmedian(f_px)), 1)
        rng = np.random.default_rng(seed)
        for sigma in pixel_noise:
            vec, info = plan_end_step(noisy_detections(exact_2d, sigma, rng), cals, normals[0], images=images)
            rec[f"noise_{sigma:g}_ring_point_error_mm"] = round(ring_point_error_mm(info["points"], truth), 1)
            w.restore(snap)
            rec[f"noise_{sigma:g}_lifted"] = bool(
                vec is not None and w.insert_and_lift(decode(vec).rings())["success"]
            )
        plans: dict[str, np.ndarray | None] = {}
        for h in normals:
            vec, info = plan_end_step(keypoints, cals, h, images=images)
            plans[h] = vec
            rec.setdefault("skeleton_error_mm", round(skeleton_error_mm(info["points"], truth), 1))
            rec.setdefault("ring_point_error_mm", round(ring_point_error_mm(info["points"], truth), 1))
            w.restore(snap)
            rec[f"lifted_{h}"] = bool(vec is not None and w.insert_and_lift(decode(vec).rings())["success"])
            rec[f"reason_{h}"] = info["end_reason"]
            if robot is not None:
                how, lifted = ("no plan", False) if vec is None else robot_end_step(robot, snap, vec)
                rec[f"robot_{h}"], rec[f"robot_lifted_{h}"] = how, lifted
        exact = next((h for h in normals if h in SKELETON_NORMALS), "tls")
        act, _ = end_action_from_skeleton(truth, normal=exact)
        w.restore(snap)
        rec["lifted_exact"] = bool(act is not None and w.insert_and_lift(act.rings())["success"])
        for h in normals:  # each plan's rings against the exact keypoints' plan by the same rule
            ref = (
                end_action_from_skeleton(truth, normal=h)[0] if h in SKELETON_NORMALS and h != exact else act
            )
            if plans[h] is not None and ref is not None:
                mm, deg = ring_errors(decode(plans[h]).rings(), ref.rings())
                rec[f"ring_centre_error_mm_{h}"], rec[f"normal_error_deg_{h}"] = round(mm, 1), round(deg, 1)
        records.append(rec)
    return records


def median_text(values: list[float], unit: str) -> str:
    """'median X unit' of the values, or 'none' without any."""
    return f"median {np.median(values):.0f} {unit}" if values else "none"


def build_parser() -> argparse.ArgumentParser:
    from iim_lerobot.planning.insertion import INSERT_NORMALS

    ap = argparse.ArgumentParser(prog="iim-benchmark end-step", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument(
        "--keypoint-path",
        type=Path,
        default=None,
        help="a trained iim_keypoint checkpoint (f); default: the released checkpoints/keypoint",
    )
    ap.add_argument("--variants", nargs="+", default=["white", "black"])
    ap.add_argument("--states", type=int, default=12, help="seeds 0..N-1 per bag (the expert's end states)")
    ap.add_argument("--normals", nargs="+", default=["tls"], choices=INSERT_NORMALS)
    ap.add_argument("--output", type=Path, default=None, help="write the per-state records here (JSON)")
    ap.add_argument(
        "--pixel-noise",
        nargs="+",
        type=float,
        default=[],
        metavar="SIGMA",
        help="also plan from the exact 2-D keypoints plus this Gaussian error (px per coordinate)",
    )
    robot_help = "also send each plan through the sim dual_kinova robot (reach fallbacks on)"
    ap.add_argument("--robot", action="store_true", help=robot_help)
    return ap


def main(argv: list[str] | None = None) -> int:
    import torch
    from lerobot_policy_iim.keypoint.modeling_iim_keypoint import IIMKeypointPolicy

    args = build_parser().parse_args(argv)
    torch.set_num_threads(int(os.environ.get("IIM_THREADS", "1")))
    if args.keypoint_path is None:
        from lerobot_policy_iim.checkpoint import SHIPPED_ROOT, shipped_part

        args.keypoint_path = shipped_part("keypoint")
        if args.keypoint_path is None:
            raise SystemExit(f"iim-benchmark end-step: no --keypoint-path and no release in {SHIPPED_ROOT}")
    print(f"f: {args.keypoint_path}", flush=True)
    detector = IIMKeypointPolicy.from_pretrained(args.keypoint_path)
    normals = tuple(args.normals)
    records = []
    for v in args.variants:
        robot = sim_robot(v) if args.robot else None
        try:
            recs = measure(detector, v, range(args.states), normals, robot, tuple(args.pixel_noise))
        finally:
            if robot is not None:
                robot.disconnect()
        records += recs
        n, err = len(recs), [r["skeleton_error_mm"] for r in recs]
        lifts = ", ".join(f"{h} {sum(r[f'lifted_{h}'] for r in recs)}/{n}" for h in normals)
        print(
            f"{v:6s}: {n} end states; lifted from f's skeleton: {lifts}; from the exact keypoints "
            f"{sum(r['lifted_exact'] for r in recs)}/{n}; skeleton error median "
            f"{np.median(err) if err else float('nan'):.0f} mm (best mirror labelling); ring points "
            f"{median_text([r['ring_point_error_mm'] for r in recs], 'mm')}"
        )
        f_px = median_text([r["f_view_error_px"] for r in recs], "px")
        print(f"        f's 2-D error in the side views: {f_px}")
        for sigma in args.pixel_noise:
            key = f"noise_{sigma:g}"
            print(f"        exact 2-D + {sigma:g} px noise: ring points "
                  f"{median_text([r[key + '_ring_point_error_mm'] for r in recs], 'mm')}, lifted "
                  f"{sum(r[key + '_lifted'] for r in recs)}/{n}")  # fmt: skip
        for h in normals:  # medians over the states that had a plan; the farther ring and the larger angle
            c = [r[f"ring_centre_error_mm_{h}"] for r in recs if f"ring_centre_error_mm_{h}" in r]
            a = [r[f"normal_error_deg_{h}"] for r in recs if f"normal_error_deg_{h}" in r]
            print(f"        {h} plan against the exact keypoints' ({len(c)}/{n} planned): ring centre "
                  f"{median_text(c, 'mm')}, insertion direction {median_text(a, 'deg')}")  # fmt: skip
        if robot is not None:
            for h in normals:
                how = [r[f"robot_{h}"] for r in recs]
                sent, refused = how.count("as sent"), sum(x.startswith(("refused", "no plan")) for x in how)
                lifted = sum(r[f"robot_lifted_{h}"] for r in recs)
                print(
                    f"        {h} through the robot: executed as sent {sent}, through a fallback "
                    f"{n - sent - refused}, refused {refused}; lifted {lifted}/{n}"
                )
    if args.output is not None:
        args.output.write_text(json.dumps(records, indent=1))
    return 0
