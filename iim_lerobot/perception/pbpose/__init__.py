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

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from iim_lerobot.perception.pbpose.config import (  # noqa: E402
    BACKGROUNDS,
    CAMERA,
    CAMERA_NAMES,
    DEPTH_TOLERANCE,
    FILLER_NAMES,
    FILLERS,
    ILLUMINATION_NAMES,
    KNOT_STATES,
    MIN_KEYPOINTS_IN_VIEW,
    OCCLUDED,
    OUTSIDE,
    PLACEMENTS,
    SIDECAR,
    SPLITS,
    SYMMETRIES,
    TASK,
    VARIANT_NAMES,
    VIEW_NAMES,
    VISIBLE,
    PBPoseConfig,
    ScenePlan,
    scene_plans,
    split_episodes,
)
from iim_lerobot.perception.pbpose.dataset import (  # noqa: E402
    PBPoseArrays,
    dataset_features,
    iter_scenes,
    load_arrays,
    parts_folder,
    read_sidecar,
    write_dataset,
)
from iim_lerobot.perception.pbpose.labels import (  # noqa: E402
    bbox_from,
    canonical_keypoint_vertices,
    look_at_quat,
    mirror_permutations,
    project_keypoints,
)
from iim_lerobot.perception.pbpose.scene import SceneGenerator, state_of_view, table_texture  # noqa: E402

__all__ = [
    "BACKGROUNDS",
    "CAMERA",
    "CAMERA_NAMES",
    "DEPTH_TOLERANCE",
    "FILLERS",
    "FILLER_NAMES",
    "ILLUMINATION_NAMES",
    "KNOT_STATES",
    "MIN_KEYPOINTS_IN_VIEW",
    "OCCLUDED",
    "OUTSIDE",
    "PLACEMENTS",
    "SIDECAR",
    "SPLITS",
    "SYMMETRIES",
    "TASK",
    "VARIANT_NAMES",
    "VIEW_NAMES",
    "VISIBLE",
    "PBPoseArrays",
    "PBPoseConfig",
    "SceneGenerator",
    "ScenePlan",
    "bbox_from",
    "canonical_keypoint_vertices",
    "dataset_features",
    "iter_scenes",
    "load_arrays",
    "look_at_quat",
    "mirror_permutations",
    "parts_folder",
    "project_keypoints",
    "read_sidecar",
    "scene_plans",
    "split_episodes",
    "state_of_view",
    "table_texture",
    "write_dataset",
]
