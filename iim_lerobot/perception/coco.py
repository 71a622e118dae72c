"""COCO keypoints for PBPose: export a split as COCO JSON plus PNG files (what pose toolkits such as
mmpose or the RLE reference read), and the OKS / AP measure of the COCO keypoint benchmark.

COCO conventions used: keypoints are a flat list ``[x1, y1, v1, x2, ...]`` with ``v`` 2 visible, 1
labelled but hidden, 0 not labelled (then ``x = y = 0``); PBPose's visibility channel already follows
it, and points outside the image (``v = 0``) are written as zeros. Boxes are ``[x, y, width, height]``;
``area`` is the bag mask's pixel count; skeleton edges are 1-based.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from iim_lerobot.task.skeleton import EDGES, KEYPOINT_NAMES, NUM_KEYPOINTS

# OKS needs a per-keypoint spread kappa_i = 2 sigma_i. COCO's person sigmas run from 0.025 (eyes) to 0.107
# (hips); bag keypoints sit on limp film without crisp landmarks, so one mid value is used for all.
OKS_SIGMA = 0.05
OKS_THRESHOLDS = np.round(np.arange(0.5, 0.951, 0.05), 2)
CATEGORY_ID = 1


def coco_dict(
    keypoints: np.ndarray,
    bbox: np.ndarray,
    area: np.ndarray,
    file_names: list[str],
    image_size: tuple[int, int],
    attributes: list[dict] | None = None,
) -> dict:
    """COCO keypoints document for N images with one bag each.

    Args:
        keypoints: (N, 19, 3) pixel x, y, visibility (2 / 1 / 0).
        bbox: (N, 4) x, y, width, height.
        area: (N,) segment area in pixels (0 falls back to the box area).
        file_names: N image file names, relative to the image folder.
        image_size: (height, width), the same for every image.
        attributes: optional per-image dict stored in each annotation (variant, placement, ...).
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"coco_dict: keypoints must have shape (N, {NUM_KEYPOINTS}, 3), got {kp.shape}")
    n = kp.shape[0]
    if np.asarray(bbox).shape != (n, 4) or len(file_names) != n or np.asarray(area).shape[0] != n:
        raise ValueError("coco_dict: keypoints, bbox, area and file_names must describe the same N images")
    if not np.isfinite(kp).all():
        raise ValueError("coco_dict: keypoints contain NaN or infinite values")
    h, w = image_size
    images, anns = [], []
    for i in range(n):
        v = kp[i, :, 2].round().astype(int)
        flat = np.where(v[:, None] > 0, kp[i, :, :2], 0.0)
        triples = np.concatenate([flat, v[:, None]], axis=1)
        box = [float(x) for x in bbox[i]]
        a = float(area[i]) if float(area[i]) > 0 else box[2] * box[3]
        images.append({"id": i + 1, "file_name": file_names[i], "height": int(h), "width": int(w)})
        ann = {
            "id": i + 1,
            "image_id": i + 1,
            "category_id": CATEGORY_ID,
            "iscrowd": 0,
            "bbox": box,
            "area": a,
            "num_keypoints": int((v > 0).sum()),
            "keypoints": [
                round(float(x), 3) if j % 3 != 2 else int(x) for j, x in enumerate(triples.ravel())
            ],
        }
        if attributes is not None:
            ann["attributes"] = attributes[i]
        anns.append(ann)
    return {
        "info": {"description": "PBPose-style plastic-bag keypoints rendered by the iim-lerobot simulator"},
        "images": images,
        "annotations": anns,
        "categories": [
            {
                "id": CATEGORY_ID,
                "name": "plastic_bag",
                "supercategory": "bag",
                "keypoints": list(KEYPOINT_NAMES),
                "skeleton": [[a + 1, b + 1] for a, b in EDGES],
            }
        ],
    }


def export_coco(
    root: str | Path,
    out_dir: str | Path,
    split: str | None = None,
    repo_id: str = "local/pbpose",
) -> Path:
    """Write ``out_dir/images/*.png`` and ``out_dir/annotations.json`` (or ``<split>.json``) for one split
    of a PBPose dataset (``None``: every frame). Returns the JSON path."""
    import cv2

    from iim_lerobot.perception.pbpose import (
        BACKGROUNDS,
        FILLER_NAMES,
        KNOT_STATES,
        PLACEMENTS,
        SPLITS,
        VARIANT_NAMES,
        load_arrays,
        read_sidecar,
    )

    side = read_sidecar(root)
    episodes = None
    if split is not None:
        if split not in side["splits"]:
            raise ValueError(f"unknown split {split!r}; this dataset has {sorted(side['splits'])}")
        episodes = side["splits"][split]
    data = load_arrays(root, episodes, repo_id=repo_id)
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    names, attrs = [], []
    vocab = {
        "label.variant": VARIANT_NAMES,
        "label.filler": FILLER_NAMES,
        "label.placement": PLACEMENTS,
        "label.knot_state": KNOT_STATES,
        "label.background": BACKGROUNDS,
        "label.split": SPLITS,
    }
    frame_in_ep: dict[int, int] = {}
    for i in range(len(data)):
        ep = int(data.episodes[i])
        k = frame_in_ep.get(ep, 0)
        frame_in_ep[ep] = k + 1
        name = f"images/scene{ep:05d}_view{k:02d}.png"
        cv2.imwrite(str(out / name), data.images[i][..., ::-1])
        names.append(name)
        a = {key.split(".", 1)[1]: v[int(data.labels[key][i])] for key, v in vocab.items()}
        a["scene"] = ep
        attrs.append(a)
    doc = coco_dict(
        data.keypoints, data.bbox, data.labels["label.area"], names, data.images.shape[1:3], attrs
    )
    path = out / f"{split or 'annotations'}.json"
    path.write_text(json.dumps(doc))
    return path


# ------------------------------------------------------------------------------------------ metrics
def oks(pred_xy: np.ndarray, gt: np.ndarray, area: np.ndarray, sigma: float = OKS_SIGMA) -> np.ndarray:
    """Object keypoint similarity (N,) of predictions (N, K, 2) against ground truth (N, K, 3), over the
    labelled points (v > 0): mean of exp(-d^2 / (2 area (2 sigma)^2)). NaN where nothing is labelled."""
    d2 = ((pred_xy - gt[..., :2]) ** 2).sum(-1)
    lab = gt[..., 2] > 0
    e = np.exp(-d2 / (2.0 * np.maximum(area, 1.0)[:, None] * (2 * sigma) ** 2))
    n = lab.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (e * lab).sum(1) / n, np.nan)


def average_precision(scores: np.ndarray, similarity: np.ndarray, threshold: float) -> float:
    """COCO's 101-point interpolated AP for one object per image and one detection per image: the
    detections ranked by score are true positives when their similarity reaches the threshold."""
    ok = np.isfinite(similarity)
    s, sim = scores[ok], similarity[ok]
    if len(s) == 0:
        return float("nan")
    order = np.argsort(-s, kind="mergesort")
    tp = (sim[order] >= threshold).astype(float)
    ctp = np.cumsum(tp)
    recall = ctp / len(s)
    precision = ctp / np.arange(1, len(s) + 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # the envelope: best precision to the right
    ap = 0.0
    for r in np.linspace(0.0, 1.0, 101):
        j = np.searchsorted(recall, r, side="left")
        ap += precision[j] if j < len(precision) else 0.0
    return float(ap / 101)


def oks_ap(pred_xy: np.ndarray, scores: np.ndarray, gt: np.ndarray, area: np.ndarray) -> dict[str, float]:
    """AP (mean over OKS 0.50:0.05:0.95), AP50 and AP75, as the COCO keypoint benchmark reports them."""
    sim = oks(pred_xy, gt, area)
    aps = {float(t): average_precision(scores, sim, float(t)) for t in OKS_THRESHOLDS}
    return {
        "AP": float(np.mean(list(aps.values()))),
        "AP50": aps[0.5],
        "AP75": aps[0.75],
        "mean_OKS": float(np.nanmean(sim)),
    }
