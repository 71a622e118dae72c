"""PBPose-style data: the generator's determinism, labels and splits, the LeRobot dataset, COCO export."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

from iim_lerobot.perception import coco
from iim_lerobot.perception.pbpose import (
    FILLER_NAMES,
    KNOT_STATES,
    PLACEMENTS,
    VARIANT_NAMES,
    PBPoseConfig,
    SceneGenerator,
    dataset_features,
    load_arrays,
    mirror_permutations,
    read_sidecar,
    scene_plans,
    split_episodes,
)
from iim_lerobot.task.skeleton import KEYPOINT_INDEX, LEFT_RING, NUM_KEYPOINTS, RIGHT_RING

REPO = Path(__file__).resolve().parents[1]
# Two variants, two scenes each; the first scenes are upright and lifted so every path of the generator runs.
TINY = PBPoseConfig(
    variants=("white", "grey"),
    scenes_per_variant=2,
    views_per_scene=3,
    image_size=(60, 80),
    seed=3,
    p_standing=0.75,
    p_in_air=1.0,
)


@pytest.fixture(scope="module")
def tiny_frames() -> list[list[dict]]:
    gen = SceneGenerator(TINY)
    try:
        return [gen.scene(p) for p in scene_plans(TINY)]
    finally:
        gen.close()


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    """The TINY dataset written by the command, in a subprocess (as a user runs it)."""
    root = tmp_path_factory.mktemp("pbpose") / "ds"
    cmd = [
        sys.executable,
        "-m",
        "iim_lerobot.cli.make_pbpose",
        "--root",
        str(root),
        "--variants",
        "white",
        "grey",
        "--scenes-per-variant",
        "2",
        "--views",
        "3",
        "--image-size",
        "60x80",
        "--seed",
        "3",
        "--p-standing",
        "0.75",
        "--p-in-air",
        "1.0",
        "--quiet",
        "--coco",
        str(root.parent / "coco"),
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", MUJOCO_GL="egl", PYTHONPATH=str(REPO))
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return root


def test_frames_have_the_documented_fields(tiny_frames) -> None:
    feats = dataset_features(TINY)
    for frames in tiny_frames:
        assert len(frames) == TINY.views_per_scene
        for f in frames:
            assert set(f) == set(feats)
            for k, ft in feats.items():
                if ft["dtype"] == "image":
                    assert f[k].shape == (60, 80, 3) and f[k].dtype == np.uint8
                else:
                    assert f[k].shape == tuple(ft["shape"]) and f[k].dtype == np.dtype(ft["dtype"]), k
            kp = f["observation.keypoints"]
            assert set(np.unique(kp[:, 2])) <= {0.0, 1.0, 2.0}
            assert (kp[:, 2] > 0).sum() >= 1
            x, y, w, h = f["observation.bbox"]
            inside = kp[kp[:, 2] > 0]
            assert w > 0 and h > 0
            assert np.all(inside[:, 0] >= x - 1e-3) and np.all(inside[:, 0] <= x + w + 1e-3)
            assert np.all(inside[:, 1] >= y - 1e-3) and np.all(inside[:, 1] <= y + h + 1e-3)


def test_labels_are_view_canonical(tiny_frames) -> None:
    """The left side (ring, side point, bottom corner) is the one on the image's left: the convention that
    makes labels learnable."""
    left = [*LEFT_RING, KEYPOINT_INDEX["left_side_mid"], KEYPOINT_INDEX["bottom_left"]]
    right = [*RIGHT_RING, KEYPOINT_INDEX["right_side_mid"], KEYPOINT_INDEX["bottom_right"]]
    for frames in tiny_frames:
        for f in frames:
            kp = f["observation.keypoints"]
            assert kp[left, 0].mean() <= kp[right, 0].mean()
            # the mesh-identity labels are the same points up to one of the four relabellings
            assert f["label.keypoints_mesh"].shape == (NUM_KEYPOINTS, 3)


def test_factors_vary_and_are_labelled(tiny_frames) -> None:
    last = [frames[-1] for frames in tiny_frames]
    variants = {VARIANT_NAMES[int(f["label.variant"][0])] for f in last}
    assert variants == {"white", "grey"}
    knots = {KNOT_STATES[int(f["label.knot_state"][0])] for f in last}
    places = {PLACEMENTS[int(f["label.placement"][0])] for f in last}
    assert "initial_stage" in knots and "in_air" in places  # the lifted, grippers-in-view state exists
    # a lifted scene shows the bag standing before the lift too: every state it passed through
    for frames in tiny_frames:
        shown = [KNOT_STATES[int(f["label.knot_state"][0])] for f in frames]
        if shown[-1] == "initial_stage":
            assert shown[0] == "untied", shown
            assert PLACEMENTS[int(frames[0]["label.placement"][0])] != "in_air"
    views = np.stack([f["label.view"] for frames in tiny_frames for f in frames])
    assert np.ptp(views[:, 0]) > 30.0 and np.ptp(views[:, 1]) > 5.0  # view angles differ
    light = np.stack([f["label.illumination"] for frames in tiny_frames for f in frames])
    assert np.ptp(light[:, 0]) > 0.05


def test_scene_is_deterministic_per_seed(tiny_frames) -> None:
    plan = scene_plans(TINY)[1]
    gen = SceneGenerator(TINY)
    try:
        again = gen.scene(plan)
    finally:
        gen.close()
    for a, b in zip(tiny_frames[1], again, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    other = SceneGenerator(PBPoseConfig(**{**TINY.to_dict(), "seed": 4}))
    try:
        diff = other.scene(plan)
    finally:
        other.close()
    assert not np.array_equal(diff[0]["observation.keypoints"], again[0]["observation.keypoints"])


def test_adjusted_scene_shows_the_bag_the_expert_adjusted_and_lifted() -> None:
    """A dropped scene the expert adjusts: its pick-and-place steps run, it declares the end, and its own
    end step lifts the bag: the states the detector meets in the IIM loop. Every scene tried runs at most
    max_adjust_steps steps, and one it lifted hangs clear of the table; the same scene without adjusting
    is the plain drop, which no expert step ran on. Whether the expert ends and lifts, and whether a drop
    lies, are rates over chaotic rollouts: seed 1's three scene plans in order, stopped once one adjusted
    scene is lifted and one plain drop lies (plan 0 here; plans 0 and 2 are lifted, all three lie)."""
    cfg = replace(
        TINY, variants=("white",), scenes_per_variant=3, views_per_scene=1, seed=1, p_standing=0.0,
        p_adjusted=1.0, max_adjust_steps=3,
    )  # fmt: skip
    gen = SceneGenerator(cfg)
    plain = SceneGenerator(replace(cfg, p_adjusted=0.0))
    lifted, lying, outcomes = 0, 0, {}
    try:
        for plan in scene_plans(cfg):
            f = gen.scene(plan)[0]
            w = gen.world("white", FILLER_NAMES[int(f["label.filler"][0])])
            steps = int(f["label.adjust_steps"][0])
            knot = KNOT_STATES[int(f["label.knot_state"][0])]
            placement = PLACEMENTS[int(f["label.placement"][0])]
            assert 0 <= steps <= cfg.max_adjust_steps, (plan.index, steps)
            assert (placement == "in_air") == (knot == "initial_stage"), (plan.index, knot, placement)
            if knot == "initial_stage":
                # hanging clear of the table on both grippers
                assert w.vertices[:, 2].min() > 0.02, plan.index
                lifted += steps >= 1
            g = plain.scene(plan)[0]
            assert int(g["label.adjust_steps"][0]) == 0, plan.index
            assert KNOT_STATES[int(g["label.knot_state"][0])] == "untied", plan.index
            lying += PLACEMENTS[int(g["label.placement"][0])] == "lying"
            outcomes[plan.index] = (steps, knot, placement, PLACEMENTS[int(g["label.placement"][0])])
            if lifted >= 1 and lying >= 1:
                break
    finally:
        gen.close()
        plain.close()
    assert lifted >= 1 and lying >= 1, outcomes


def test_rig_views_are_the_loops_side_cameras_and_leave_the_random_views_as_they_were() -> None:
    """With ``p_rig_view`` a share of the views is taken from the rig's own side camera poses (within the
    jitter) at the rig's field of view; the other views, drawn from the same stream as without rig views,
    are the very frames the scene had without them."""
    from iim_lerobot.perception.pbpose.config import RIG_VIEW_JITTER_M
    from iim_lerobot.task.cameras import SIDE_FOVY_DEG, side_view_positions

    cfg = replace(
        TINY, variants=("white",), scenes_per_variant=1, views_per_scene=8, p_standing=1.0, p_in_air=0.0
    )
    plan = scene_plans(cfg)[0]
    frames = {}
    for share in (0.0, 0.5):
        gen = SceneGenerator(replace(cfg, p_rig_view=share))
        try:
            frames[share] = gen.scene(plan)
        finally:
            gen.close()
    rig = side_view_positions()
    n_rig = 0
    for a, b in zip(frames[0.0], frames[0.5], strict=True):
        cam = b["label.camera"][4:].reshape(3, 4)  # T_world_camera: its last column is the camera's position
        near = float(np.linalg.norm(rig - cam[:, 3], axis=1).min())
        is_rig = bool(np.isclose(b["label.view"][3], SIDE_FOVY_DEG) and b["label.view"][4] == 0.0)
        if is_rig:
            n_rig += 1
            assert near < 4 * np.sqrt(3) * RIG_VIEW_JITTER_M, near  # at a rig camera, not a random pose
        else:
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert 1 <= n_rig <= 7, n_rig  # 8 views at a share of one half


def test_adjusted_to_the_end_a_scene_ends_where_the_expert_declares_the_end() -> None:
    """``adjust_to_end``: the expert runs until it declares the end (or its budget is spent), so the last
    state shown is the one the end step triangulates; the expert, asked again there, declares the end (a
    rate: a scene whose next step broke the world ends at the state before it, which may be no end)."""
    from iim_lerobot.expert import expert_action_from_state
    from iim_lerobot.sim.state import world_state
    from iim_lerobot.task.actions import Primitive, decode
    from iim_lerobot.task.primitives import MAX_GRASPS
    from iim_lerobot.task.state import encode_state

    cfg = replace(TINY, variants=("white",), scenes_per_variant=2, views_per_scene=2, seed=1, p_standing=0.0,
                  p_adjusted=1.0, p_in_air=0.0, adjust_to_end=True)  # fmt: skip
    gen = SceneGenerator(cfg)
    ended = 0
    try:
        for plan in scene_plans(cfg):
            last = gen.scene(plan)[-1]
            steps = int(last["label.adjust_steps"][0])
            assert 0 <= steps <= MAX_GRASPS - 1, steps
            w = gen.world("white", FILLER_NAMES[int(last["label.filler"][0])])  # left at the last state shown
            a = decode(expert_action_from_state(encode_state(world_state(w, grasps=steps))))
            ended += a.kind is Primitive.END
    finally:
        gen.close()
    assert ended >= 1


def test_splits_by_seed_and_grey_held_out() -> None:
    cfg = PBPoseConfig(scenes_per_variant=20, seed=5)
    plans = scene_plans(cfg)
    sp = split_episodes(plans)
    assert sorted(sp["train"] + sp["val"] + sp["test"]) == list(range(cfg.num_scenes))
    assert not set(sp["train"]) & set(sp["test"]) and not set(sp["val"]) & set(sp["test"])
    assert (len(sp["train"]), len(sp["val"]), len(sp["test"])) == (64, 8, 8)
    var = {p.index: p.variant for p in plans}
    assert {var[i] for i in sp["test"]} == set(VARIANT_NAMES)
    assert all(var[i] == "grey" for i in sp["grey"]) and len(sp["grey"]) == 20
    assert all(var[i] != "grey" for s in ("train_no_grey", "val_no_grey", "test_no_grey") for i in sp[s])
    assert split_episodes(scene_plans(cfg)) == sp  # the same seed gives the same splits
    assert split_episodes(scene_plans(PBPoseConfig(scenes_per_variant=20, seed=6))) != sp


def test_bad_config_is_refused_naming_the_field() -> None:
    with pytest.raises(ValueError, match="purple"):
        PBPoseConfig(variants=("white", "purple")).validate()
    with pytest.raises(ValueError, match="fillers"):
        PBPoseConfig(fillers=("sand",)).validate()
    with pytest.raises(ValueError, match="split_fractions"):
        PBPoseConfig(split_fractions=(0.5, 0.1, 0.1)).validate()


def test_mesh_mirror_permutations_are_involutions(white_world) -> None:
    perms = mirror_permutations(white_world.mesh.points)
    ident = np.arange(len(white_world.mesh.points))
    for name, p in perms.items():
        np.testing.assert_array_equal(p[p], ident, err_msg=name)
    assert not np.array_equal(perms["left_right"], ident)


def test_dataset_on_disk_and_coco_export(tiny_root: Path) -> None:
    info = json.loads((tiny_root / "meta" / "info.json").read_text())
    feats = info["features"]
    assert feats["observation.keypoints"]["dtype"] == "float32" and feats["observation.keypoints"][
        "shape"
    ] == [19, 3]
    assert feats["observation.bbox"]["dtype"] == "float32" and feats["observation.bbox"]["shape"] == [4]
    assert feats["observation.image"]["shape"] == [60, 80, 3]
    assert info["total_episodes"] == 4 and info["total_frames"] == 12
    side = read_sidecar(tiny_root)
    assert side["splits"]["grey"] == [1, 3]
    data = load_arrays(tiny_root)
    assert data.images.shape == (12, 60, 80, 3) and data.keypoints.shape == (12, 19, 3)
    assert data.keypoints.dtype == np.float32 and data.bbox.dtype == np.float32
    # the COCO files the command wrote
    doc = json.loads((tiny_root.parent / "coco" / "train.json").read_text())
    assert len(doc["images"]) == len(doc["annotations"]) == 12
    ann = doc["annotations"][0]
    assert len(ann["keypoints"]) == 57 and set(ann["keypoints"][2::3]) <= {0, 1, 2}
    assert ann["num_keypoints"] == sum(v > 0 for v in ann["keypoints"][2::3])
    assert all(ann["keypoints"][3 * i] == 0 for i in range(19) if ann["keypoints"][3 * i + 2] == 0)
    cat = doc["categories"][0]
    assert len(cat["keypoints"]) == 19 and min(min(e) for e in cat["skeleton"]) == 1
    assert (tiny_root.parent / "coco" / doc["images"][0]["file_name"]).is_file()
    assert ann["attributes"]["variant"] in VARIANT_NAMES


def test_oks_ap_measure() -> None:
    rng = np.random.default_rng(0)
    gt = np.concatenate([rng.uniform(0, 100, (20, 19, 2)), np.full((20, 19, 1), 2.0)], axis=2)
    area = np.full(20, 2500.0)
    perfect = coco.oks_ap(gt[..., :2], np.ones(20), gt, area)
    assert perfect["AP"] == pytest.approx(1.0)
    far = coco.oks_ap(gt[..., :2] + 40.0, np.ones(20), gt, area)
    assert far["AP"] == pytest.approx(0.0)
    # half the images good: ranking them first by score gives a higher AP than ranking them last
    pred = gt[..., :2].copy()
    pred[10:] += 40.0
    good_first = coco.oks_ap(pred, np.r_[np.ones(10), np.zeros(10)], gt, area)["AP"]
    good_last = coco.oks_ap(pred, np.r_[np.zeros(10), np.ones(10)], gt, area)["AP"]
    assert good_first > good_last
    with pytest.raises(ValueError, match="NaN"):
        coco.coco_dict(np.full((1, 19, 3), np.nan), np.zeros((1, 4)), np.zeros(1), ["a.png"], (60, 80))


def test_interrupted_generation_resumes_to_the_same_dataset(tmp_path: Path, monkeypatch) -> None:
    """Stopped after its first shard and a part of the second, the same call keeps the finished shard,
    redoes the unfinished one and ends with the dataset an uninterrupted run
    writes; another config is refused naming the field, and so is a finished dataset."""
    from iim_lerobot.perception.pbpose import dataset as pbpose_dataset
    from iim_lerobot.perception.pbpose import parts_folder, write_dataset

    cfg = replace(TINY, views_per_scene=2, p_standing=0.0, p_in_air=0.0, p_adjusted=0.0)
    ref = write_dataset(cfg, "local/pbpose", tmp_path / "ref", progress=False, shard_scenes=2)

    real = pbpose_dataset.iter_scenes

    def stops_after(n: int):
        def gen(*a, **k):
            for i, frames in enumerate(real(*a, **k)):
                if i == n:
                    raise KeyboardInterrupt
                yield frames

        return gen

    root = tmp_path / "ds"
    monkeypatch.setattr(pbpose_dataset, "iter_scenes", stops_after(3))
    with pytest.raises(KeyboardInterrupt):
        write_dataset(cfg, "local/pbpose", root, progress=False, shard_scenes=2)
    parts = parts_folder(root)
    assert (parts / "shard_0000" / "shard.json").is_file()
    assert not (parts / "shard_0001" / "shard.json").exists() and not (root / "meta" / "pbpose.json").exists()

    with pytest.raises(ValueError, match="views_per_scene"):
        write_dataset(replace(cfg, views_per_scene=3), "local/pbpose", root, progress=False, shard_scenes=2)

    scenes_seen: list[int] = []

    def counts(*a, **k):
        for frames in real(*a, **k):
            scenes_seen.append(int(frames[0]["label.scene"][0]))
            yield frames

    monkeypatch.setattr(pbpose_dataset, "iter_scenes", counts)
    write_dataset(cfg, "local/pbpose", root, progress=False, shard_scenes=2)
    assert scenes_seen == [2, 3]  # only the unfinished shard was generated again
    assert not parts.exists()  # merged, the shards are removed
    a, b = load_arrays(ref), load_arrays(root)
    np.testing.assert_array_equal(a.episodes, b.episodes)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    assert read_sidecar(root)["scene_counts"] == read_sidecar(ref)["scene_counts"]
    with pytest.raises(FileExistsError, match="finished"):
        write_dataset(cfg, "local/pbpose", root, progress=False, shard_scenes=2)
