"""Gymnasium envs of the bag world. One step executes one whole primitive (see ``iim_lerobot.task.actions``).

Tasks: ``full`` (drop -> standing pose -> insert-and-lift -> knot), ``adjust`` (drop -> standing pose, ends
with the insert-and-lift that decides success: the paper's ASR) and ``knot`` (from the in-air initial
stage: the paper's KSR). At most ``MAX_GRASPS`` pick-and-place steps, as in the paper.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from iim_lerobot.expert import expert_adjust  # the knot task starts where the expert stands the bag
from iim_lerobot.kinematics.robot_state import AGENT_POS_DIM
from iim_lerobot.sim.state import STATE_DIM, world_state
from iim_lerobot.sim.variants import BagParams, resolve_bag
from iim_lerobot.sim.world import BagWorld
from iim_lerobot.task import actions as A
from iim_lerobot.task import cameras as rig
from iim_lerobot.task.primitives import ARMS, MAX_GRASPS
from iim_lerobot.task.state import (
    STAGE_ADJUST,
    STAGE_DONE,
    STAGE_KNOT1,
    STAGE_KNOT2,
    EnvState,
    encode_state,
)

TASKS = ("full", "adjust", "knot")
MAX_STEPS = {"full": MAX_GRASPS + 3, "adjust": MAX_GRASPS + 1, "knot": 2}
MIN_GRASP_SEPARATION = A.MIN_GRASP_SEPARATION  # re-exported: the env refuses closer p2 grasps


class PlasticBagEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self,
        task: str = "full",
        bag: str | BagParams | dict = "white",
        render_mode: str | None = "rgb_array",
        side_views: int = rig.NUM_SIDE_VIEWS,
        top_size: tuple[int, int] = rig.TOP_SIZE,
        side_size: tuple[int, int] = rig.SIDE_SIZE,
        wrist_size: tuple[int, int] = rig.WRIST_SIZE,
    ):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; tasks: {TASKS}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} must be 'rgb_array' or None")
        self.task = task
        self.render_mode = render_mode
        self.params = resolve_bag(bag)
        if self.params.gusset_depth == 0.0:
            raise ValueError(
                "bag parameter gusset_depth=0 (the flat bag) is a reference of the world's benchmarks "
                "(iim-benchmark loops --flat), not a bag of the env: its mesh has another environment_state "
                "layout; give a gusset_depth of at least 0.04"
            )
        self.world = BagWorld(self.params, side_views, tuple(top_size), tuple(side_size), tuple(wrist_size))
        cams = {}
        for name in self.world.camera_names():
            h, w = self.world.camera_size(name)
            cams[name] = spaces.Box(0, 255, (h, w, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict(cams),
                "agent_pos": spaces.Box(-np.inf, np.inf, (AGENT_POS_DIM,), dtype=np.float32),
                "environment_state": spaces.Box(-np.inf, np.inf, (STATE_DIM,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(A.ACTION_LOW, A.ACTION_HIGH, dtype=np.float32)
        self.stage = STAGE_ADJUST
        self.grasps = 0
        self._seed = 0

    # ------------------------------------------------------------------ observations
    def _state(self) -> EnvState:
        return world_state(self.world, self.stage, self.grasps)

    def environment_state(self) -> np.ndarray:
        """The privileged ``environment_state`` row (layout in ``iim_lerobot.task.state``) of the current
        world, without rendering: what the expert reads."""
        return encode_state(self._state())

    def _obs(self) -> dict:
        w = self.world
        held = [float(len(w.held[a]) > 0) for a in ARMS]
        agent = np.concatenate([w.gripper_pos("right"), w.gripper_pos("left"), held]).astype(np.float32)
        pixels = {name: w.render(name) for name in w.camera_names()}
        state = self.environment_state()
        if not np.all(np.isfinite(state)):
            raise FloatingPointError("environment_state holds non-finite values after the health check")
        return {"pixels": pixels, "agent_pos": agent, "environment_state": state}

    def _info(self, success: bool, **extra) -> dict:
        h = self.world.health
        standing, why = self.world.standing_pose()
        return {
            "is_success": bool(success),
            "stage": self.stage,
            "grasps": self.grasps,
            "standing": standing,
            "standing_reason": why,
            "unstable": h.unstable,
            "filler_out": h.filler_out,
            "off_table": h.off_table,
            "filler_outside_m": h.filler_outside,
            "health_notes": list(h.notes),
            "drop_draws": self.world.drop_draws,
            **extra,
        }

    # ------------------------------------------------------------------ gym API
    def reset(self, seed: int | None = None, options: dict | None = None):
        """``options={"pose": "upright"}`` (tasks ``full`` and ``adjust``) sets the bag down standing instead
        of the paper's random drop: a start for developing and testing the end step and the robot's reach of
        it; an episode started so is not one of the paper's."""
        super().reset(seed=seed)
        self._seed = int(self.np_random.integers(2**31 - 1)) if seed is None else int(seed)
        self.grasps = 0
        options = dict(options or {})
        pose = options.pop("pose", "drop")
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; the env takes 'pose'")
        if self.task == "knot":
            if pose != "drop":
                raise ValueError(f"reset pose={pose!r}: the knot task starts from its in-air stage")
            self._reset_in_air(self._seed)
        else:
            self.world.reset(self._seed, pose=pose)
            self.stage = STAGE_ADJUST
        return self._obs(), self._info(False)

    def restore(self, snapshot) -> tuple[dict, dict]:
        """Put the world back into a ``BagWorld.snapshot()`` (same bag variant) in the adjusting stage with
        no grasp used, as ``reset`` would leave it: benchmarks replay a stored state. Returns (obs, info)."""
        self.world.restore(snapshot)
        self.stage, self.grasps = STAGE_ADJUST, 0
        return self._obs(), self._info(False)

    def _reset_in_air(self, seed: int) -> None:
        """The knot task starts from the in-air initial stage the whole task reaches: a dropped bag adjusted
        by the expert and lifted by its insert-and-lift. A bag set upright by hand and lifted is not that
        stage: its loops flop outwards and are entered from above, where an adjusted bag's stand and are
        entered level, so its handles hang differently. Sub-seeds are tried until the expert lifts one
        cleanly."""
        w = self.world
        for k in range(20):
            w.reset(seed * 31 + k, pose="drop")
            # the whole task fails at its MAX_GRASPS-th grasp, so its end comes after at most one fewer
            _, end = expert_adjust(w, MAX_GRASPS - 1)
            if end is not None and w.insert_and_lift(end.rings())["success"] and w.health.ok:
                self.stage, self.grasps = STAGE_KNOT1, 0
                return
        raise RuntimeError(f"knot reset: no sub-seed of seed {seed} reached the in-air initial stage")

    def step(self, action):
        if self.stage == STAGE_DONE:
            raise RuntimeError("step() called after the episode ended; call reset()")
        a = A.decode(action)
        extra: dict = {"primitive": a.kind.name}
        w = self.world
        refusal = self._refusal(a)
        if refusal is not None:
            # A well-formed action whose primitive does not fit the stage (a knot while adjusting, p2 with
            # the grippers on top of each other) ends the episode as a failure and moves nothing: a policy
            # learns that it failed, and a recording never holds a primitive the robot could not execute.
            self.stage = STAGE_DONE
            return self._obs(), 0.0, True, False, self._info(False, invalid_action=refusal, **extra)
        success, terminated = False, False
        if self.stage == STAGE_ADJUST:
            if a.kind in (A.Primitive.P1, A.Primitive.P2):
                # what C_right's image showed when the pick was chosen (ground truth, for the picks)
                extra["top_view"] = rig.top_view_coverage(w.vertices, w.mesh.handle_vertices)
                extra.update(w.pick_and_place(a.grasps(), int(a.place)))
                self.grasps += 1
                if self.grasps >= MAX_GRASPS:
                    terminated = True
            else:
                res = w.insert_and_lift(a.rings())
                extra["insert_and_lift"] = res
                if self.task == "adjust" or not res["success"]:
                    success, terminated = res["success"], True
                else:
                    self.stage = STAGE_KNOT1
        else:
            want = A.Primitive.KNOT1 if self.stage == STAGE_KNOT1 else A.Primitive.KNOT2
            res = w.knot_action(1 if want is A.Primitive.KNOT1 else 2, a.goal)
            extra["knot"] = res
            if not res["success"]:
                terminated = True
            elif want is A.Primitive.KNOT1:
                self.stage = STAGE_KNOT2
            else:
                success, terminated = True, True
        if not w.health.ok:
            terminated = True
            success = False
        if terminated:
            self.stage = STAGE_DONE
        obs = self._obs()
        return obs, float(success), terminated, False, self._info(success, **extra)

    def _refusal(self, a: A.MacroAction) -> str | None:
        """Why a well-formed action cannot run in the current stage, or None when it can."""
        if self.stage == STAGE_ADJUST:
            if a.kind not in (A.Primitive.P1, A.Primitive.P2, A.Primitive.END):
                return f"action kind {a.kind.name} is not allowed while adjusting (P1, P2 or END)"
            if a.kind is A.Primitive.P2 and np.linalg.norm(a.L[:2] - a.R[:2]) < MIN_GRASP_SEPARATION:
                return (
                    f"p2 grasp points L={a.L.round(3).tolist()} and R={a.R.round(3).tolist()} are closer "
                    f"than the {MIN_GRASP_SEPARATION * 100:.0f} cm the two grippers need"
                )
            return None
        want = A.Primitive.KNOT1 if self.stage == STAGE_KNOT1 else A.Primitive.KNOT2
        if a.kind is not want:
            return f"action kind {a.kind.name} given where the knot needs {want.name}"
        return None

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.world.render("top")

    def close(self):
        self.world.close()
