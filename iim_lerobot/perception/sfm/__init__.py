"""Grasp depth from a sparse structure-from-motion cloud of the side views, as the paper estimates it.

The paper reconstructs a sparse cloud from the h = 15 side views of C_left with COLMAP and reads the grasp
height at a grasp point (x, y) as the mean z of the 10 highest points inside a vertical cylinder of 1 cm
radius around it. Here:

* :func:`sparse_cloud` runs pycolmap on the views: SIFT extraction, matching with geometric verification,
  then triangulation with the *known* camera poses (``pycolmap.triangulate_points`` on a reconstruction
  built from our calibrations), so no pose is estimated and the cloud is metric, in the world frame.
  Everything COLMAP writes lives in a temporary directory that is removed on return. The bag masks come
  from the project's one segmentation, :mod:`iim_lerobot.perception.segmentation`. It has two presets:
  the exhaustive pipeline (:data:`SFM_EXHAUSTIVE`, the defaults) and the fast one (:data:`SFM_FAST`,
  ``sparse_cloud(images, cals, **SFM_FAST)``), below.
* :func:`grasp_depth` applies the paper's cylinder rule and, when the cylinder holds too few points,
  a documented fallback whose name and reason are returned with the number, never a silent guess.

The exhaustive pipeline (``SFM_EXHAUSTIVE``; choices that differ from COLMAP's defaults, and why, measured
on the simulated side views, 320 x 240):

* Images are upscaled (``upscale=2``, cubic) before extraction, with the intrinsics scaled to match: at
  the native size the bag covers ~100 x 80 pixels and SIFT finds too few stable features on the print.
* ``peak_threshold`` is lowered from COLMAP's 0.0067 to 0.002 for the same reason (low-contrast print).
* All V (V - 1) / 2 = 105 pairs are matched by COLMAP and verified by its RANSAC.
* Two-view tracks are kept: with known poses a two-view point is as metric as any, and the cylinder
  rule needs density more than long tracks.
* Points more than 5 mm below the table top (``min_z``; z = 0 is the table surface in the table frame of
  :mod:`iim_lerobot.task.actions`) are dropped: nothing under the opaque table can be seen, so they are
  mismatches, mostly between repeats of the bag's checker print, and they otherwise end up inside grasp
  cylinders where the top film is sparsely reconstructed (they were the main source of large errors).
* Everything runs on ``num_threads`` threads (default 1) with fixed random seeds, so a run is repeatable.

It takes 12-20 s a call on one core, where one IIM decision must take <= 1.5 s. The fast pipeline
(``SFM_FAST``) keeps the known-pose triangulation, the two-view tracks and ``min_z`` and changes the rest:

* **Segmentation and crop** (``segment=True``, ``crop=True``).
  :func:`iim_lerobot.perception.segmentation.segment_side_views` finds the bag by its colour against the
  table's (no ground-truth mask; its docstring gives its recall and precision against
  ``BagWorld.bag_mask``), and each view is cut to the bounding box of its mask (~28% of the view) before
  SIFT, which only keeps features inside the (dilated) mask. Most SIFT features of a whole view lie on
  the table's speckle texture: they cost extraction and, quadratically, matching time and add nothing to
  a grasp on the bag.
  Triangulated points must project into the masks of half the views that see them, as with given masks.
* **OpenCV's SIFT at the native size with a finer first scale** (``extractor="opencv"``, ``upscale=1``,
  ``sift_sigma=0.8``, ``peak_threshold=0.003``). The bag's print is a pixel-scale speckle: what made the
  upscaling necessary is the *smallest blob size*, not the pixels. OpenCV's SIFT doubles the image itself;
  blurring the first level at 0.8 instead of 1.6 of those pixels finds about as many fine blobs on the
  bag as ``upscale=2`` with the default blur (1 100 against 1 200 a view at peak threshold 0.002), on a
  quarter of the pixels, and OpenCV's implementation is ~4x faster than COLMAP's on one core at the same
  size. Keypoints and descriptors go into COLMAP's database in COLMAP's conventions.
* **Neighbour pairs matched along the known epipolar geometry** (``matching="epipolar"``,
  ``neighbours=4``, ``epipolar_px=1.5``): each view is paired with its 4 nearest views by viewing
  direction (:func:`neighbour_pairs`; 34 pairs of the 15 views instead of 105; with COLMAP's SIFT and
  matcher on the upscaled views, 4 neighbours gave errors of 1.0 / 4.0 mm, 6 neighbours 1.1 / 4.0 mm and
  all pairs 1.1 / 3.4 mm, opaque film, median / p90), and a keypoint is matched only with keypoints
  within 1.5 px of its epipolar line, by the mutual nearest descriptor with COLMAP's distance and ratio
  tests (the ratio against the whole image); see :func:`.matching.epipolar_match`. The geometry is
  known, so no RANSAC is run and the matches are written as verified pairs.

Measured on 16 seeded drops (white and red bags, seeds 0-7, rendered by ``BagWorld``), no masks given
(as the policy calls it); grasp points: the 106 handle keypoints visible in the top view; truth: the top
film height there (the mesh's highest crossing plus the film radius); both pipelines on the same views in
one run, one thread, each call timed twice and the lower kept, median over the drops (this project's
2-core machines with the other core busy, so the same call varied by up to ~1.8x between runs):

=================  ==========  ===============================  ======  ==========  ===============
film               pipeline    ms per call                      points  "sfm" rule  error median /
                               (SIFT / matching / triangul.)                        p90 (mm)
=================  ==========  ===============================  ======  ==========  ===============
stock (0.8 alpha)  exhaustive  17 520 (8 480 / 8 680 / 180)     3 640   60%         10.4 / 25.9
stock (0.8 alpha)  fast          412 (171 / 161 / 15)             555   42%         11.0 / 29.8
opaque             exhaustive  17 710 (8 630 / 8 700 / 220)     4 560   82%         1.1 / 3.4
opaque             fast          491 (174 / 216 / 24)           1 150   62%         1.3 / 3.9
=================  ==========  ===============================  ======  ==========  ===============

The fast total also holds the segmentation (11-17 ms) and writing the images (11-22 ms). "sfm rule": the
share of grasps the 1 cm cylinder held enough points for; the others took the first fallback
(``"sfm_wide"``), none needed more. The fast cloud is sparser, so it falls back more often, but its
errors stay those of the exhaustive pipeline (opaque film, rule grasps only: median 0.7 mm, p90 3.4 mm
fast; 1.0 / 3.4 exhaustive). Alternatives measured (opaque film, same grasps): the fast preset
with ``peak_threshold=0.002`` gives 1 510 points, 70% rule, 1.1 / 4.0 mm at ~0.7 s, and that with 3
neighbours 1.1 / 4.1 mm; capping ``max_features`` at 1 000 costs accuracy (1.3 / 5.6 mm); on whole
native views matched by COLMAP (``matching="neighbours"``), OpenCV's SIFT at its default ``sift_sigma``
finds too few features on the bag (4.2 / 13.1 mm), and so does COLMAP's at ``upscale=1`` (3.5 / 10.9
mm).

The stock films are translucent, and MuJoCo blends the layers under the top one into the rendered print,
so SIFT matches them as well and both pipelines read the grasp ~1 cm low (``iim-benchmark
perception --film``); with an opaque film the pipeline itself is what is measured.
The fast pipeline's first call in a process takes ~0.2 s more (OpenCV's and COLMAP's one-time set-up).
Other options: ``matching="neighbours"`` (the neighbour pairs through COLMAP's matcher and RANSAC),
``extractor``, ``max_features`` and ``first_octave`` can be combined freely; ``timings`` reports the
stages of one call.

Modules, by stage: :mod:`.config` (the presets and input checks), :mod:`.features` (the views written for
COLMAP and their SIFT features), :mod:`.matching` (view pairs and matching), :mod:`.cameras` (COLMAP
cameras and the posed reconstruction), :mod:`.cloud` (:func:`sparse_cloud`: the stages in order,
triangulation and the point filters), :mod:`.depth` (:func:`grasp_depth`). pycolmap is imported only when
a cloud is built.
"""

from iim_lerobot.perception.sfm.cloud import sparse_cloud
from iim_lerobot.perception.sfm.config import SFM_EXHAUSTIVE, SFM_FAST
from iim_lerobot.perception.sfm.depth import GRASP_RADIUS, GRASP_TOP_K, GraspDepth, grasp_depth
from iim_lerobot.perception.sfm.matching import neighbour_pairs

__all__ = [
    "GraspDepth",
    "grasp_depth",
    "sparse_cloud",
    "neighbour_pairs",
    "SFM_EXHAUSTIVE",
    "SFM_FAST",
    "GRASP_RADIUS",
    "GRASP_TOP_K",
]
