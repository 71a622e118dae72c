"""LeRobot ``EnvConfig`` ``plastic_bag``: the simulated bag world of ``iim_lerobot.envs`` for lerobot-*.

How LeRobot 0.4.4 uses an env config (read in the installed sources, not guessed):

- Discovery (``lerobot/utils/import_utils.py: register_third_party_plugins``, called first by every
  ``lerobot-*`` main): for each installed distribution whose metadata ``Name`` starts with
  ``lerobot_policy_`` (or ``lerobot_robot_``, ``lerobot_camera_``, ``lerobot_teleoperator_``) it runs
  ``importlib.import_module(Name)``; failures are only logged. So this package's ``__init__`` imports
  this module, and its ``EnvConfig.register_subclass`` decorator makes ``--env.type=plastic_bag`` parse.
- Building (``lerobot/envs/factory.py: make_env``): if ``cfg.gym_id`` is not in the gymnasium registry it
  imports ``cfg.package_name`` (default ``gym_<type>``; overridden here to ``iim_lerobot.envs``, whose
  import registers the ids), then ``gym.make(cfg.gym_id, disable_env_checker=cfg.disable_env_checker,
  **cfg.gym_kwargs)`` wrapped in a ``SyncVectorEnv`` (``AsyncVectorEnv`` with ``--eval.use_async_envs``),
  ``autoreset_mode=SAME_STEP``; result ``{cfg.type: {0: vec_env}}``. ``gym_kwargs`` is an abstract property.
- Observations (``lerobot/envs/utils.py: preprocess_observation``): only these keys survive:
  ``pixels`` (one array -> ``observation.image``; a dict -> ``observation.images.<cam>``, uint8 HWC ->
  float32 CHW in [0, 1]), ``environment_state`` -> ``observation.environment_state`` (float32),
  ``agent_pos`` -> ``observation.state`` (float32); (``robot_state``, ``policy``, ``camera_obs`` too).
- Features (``env_to_policy_features``): every key of ``cfg.features`` must be in ``cfg.features_map``;
  VISUAL shapes are given HWC and turned CHW; ``make_policy`` puts the ACTION-typed features into
  ``policy.config.output_features`` and the rest into ``input_features`` (when those are empty).
- lerobot-eval (``scripts/lerobot_eval.py``): max steps come from ``env.call("_max_episode_steps")`` (the
  TimeLimit of the registration, or ``max_episode_steps`` passed to ``gym.make``); success is read only from
  ``info["final_info"]["is_success"]`` when an episode ends; videos are ``env.render()`` frames after reset
  and after each step, written at ``metadata["render_fps"]`` to ``<output_dir>/videos/<type>_0/``;
  ``eval_info.json`` has ``overall.pc_success``. ``cfg.fps`` is not used by lerobot-eval.
- CLI values are YAML-parsed by draccus before they reach a ``str`` field: ``--env.bag='{"a": 1}'`` arrives
  as the Python ``str()`` of a dict, hence ``parse_bag`` also accepts a Python dict literal. YAML keeps
  ``1.2e8`` (no dot) a string and ``"width": }`` becomes None: ``variants.resolve_bag`` takes numeric strings
  and names a parameter without a value. A value that is not YAML at all (a missing brace) fails inside
  draccus; ``config_common``'s exception hook prints it as one line naming the argument.
- Errors here are ``config_common.IIMConfigError`` naming the ``--env.<field>``: uncaught, each is printed
  as one line (draccus wraps them in its ``ParsingError``; the hook prints the message from inside it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from iim_lerobot.kinematics.robot_state import AGENT_POS_DIM
from iim_lerobot.task.actions import ACTION_DIM
from iim_lerobot.task.cameras import NUM_SIDE_VIEWS, SIDE_SIZE, TOP_SIZE, WRIST_SIZE, side_view_names
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_policy_iim.config_common import IIMConfigError

# task -> gymnasium id registered by ``import iim_lerobot.envs``.
GYM_IDS: dict[str, str] = {
    "full": "iim/PlasticBag-v0",  # the whole task: adjust the bag, insert-and-lift, knot (FSR)
    "adjust": "iim/PlasticBagAdjust-v0",  # adjusting until a valid insert-and-lift is possible (ASR)
    "knot": "iim/PlasticBagKnot-v0",  # knot actions from the in-air initial stage (KSR)
}
ENV_PACKAGE = "iim_lerobot.envs"


def _state_dims() -> tuple[int, int]:
    """(environment_state, agent_pos) lengths, imported lazily from the env package."""
    from iim_lerobot.sim import state  # lazy: the bag mesh sets its length

    return int(state.STATE_DIM), AGENT_POS_DIM


def parse_bag(bag: str) -> str | dict[str, Any]:
    """A variant name stays a string; a JSON object string becomes a dict of overrides for the env
    (``variants.bag_from_text``; a Python dict literal, what the lerobot CLI makes of a JSON value, too)."""
    from iim_lerobot.sim.variants import bag_from_text

    try:
        return bag_from_text(bag)
    except ValueError as e:
        raise IIMConfigError(f"--env.bag={bag!r}: {e}") from e


def check_bag(bag: str) -> None:
    """``--env.bag`` must name a variant or hold overrides ``variants.resolve_bag`` accepts."""
    from iim_lerobot.sim.variants import resolve_bag

    try:
        resolve_bag(parse_bag(bag))
    except IIMConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise IIMConfigError(f"--env.bag={bag!r}: {e}") from e


def _task_error(task: str) -> IIMConfigError:
    return IIMConfigError(f"--env.task={task!r}: unknown plastic_bag task; choose one of {sorted(GYM_IDS)}")


@EnvConfig.register_subclass("plastic_bag")
@dataclass
class PlasticBagEnv(EnvConfig):
    """The simulated plastic-bag world; one env step executes one macro action (``iim_lerobot.task.actions``).

    Args:
        task: ``full`` (whole task), ``adjust`` (adjusting stage only) or ``knot`` (knot from the in-air
            initial stage); picks the gymnasium id, see ``GYM_IDS``.
        bag: a bag variant name (``white``, ``red``, ``black``, ``grey``) or a JSON object of parameter
            overrides such as ``'{"variant": "red", "width": 0.4}'``, passed to the env as a dict.
        fps: nominal frame rate of the macro-action stream (recorded datasets use frame_index / fps).
        episode_length: maximum macro actions per episode; ``None`` keeps the registration's
            ``max_episode_steps``.
        render_mode: gymnasium render mode; ``rgb_array`` makes ``render()`` return the top view (videos).
        side_views: number h of side views of C_left (``pixels/side_00`` ...).
        side_height, side_width, top_height, top_width, wrist_height, wrist_width: image sizes in pixels.
    """

    task: str = "full"
    bag: str = "white"
    fps: int = 1
    episode_length: int | None = None
    render_mode: str = "rgb_array"
    side_views: int = NUM_SIDE_VIEWS
    side_height: int = SIDE_SIZE[0]
    side_width: int = SIDE_SIZE[1]
    top_height: int = TOP_SIZE[0]
    top_width: int = TOP_SIZE[1]
    wrist_height: int = WRIST_SIZE[0]
    wrist_width: int = WRIST_SIZE[1]
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
        }
    )

    def __post_init__(self) -> None:
        if self.task not in GYM_IDS:
            raise _task_error(self.task)
        check_bag(self.bag)  # fail at parse time, naming the parameter
        if self.side_views < 0:
            raise IIMConfigError(f"--env.side_views={self.side_views} must be >= 0")
        for name in ("side_height", "side_width", "top_height", "top_width", "wrist_height", "wrist_width"):
            if getattr(self, name) < 1:
                raise IIMConfigError(f"--env.{name}={getattr(self, name)} must be >= 1 pixel")
        if self.episode_length is not None and self.episode_length < 1:
            raise IIMConfigError(f"--env.episode_length={self.episode_length} must be >= 1")
        state_dim, agent_dim = _state_dims()
        self.features[ACTION] = PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(agent_dim,))
        self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(state_dim,))
        for cam, (h, w) in self.camera_sizes().items():
            key = f"pixels/{cam}"
            self.features[key] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 3))
            self.features_map[key] = f"{OBS_IMAGES}.{cam}"

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """Camera name -> (height, width) of the ``pixels`` dict the env returns."""
        cams = {"top": (self.top_height, self.top_width)}
        cams.update({name: (self.side_height, self.side_width) for name in side_view_names(self.side_views)})
        cams["wrist_left"] = (self.wrist_height, self.wrist_width)
        cams["wrist_right"] = (self.wrist_height, self.wrist_width)
        return cams

    @property
    def package_name(self) -> str:
        return ENV_PACKAGE

    @property
    def gym_id(self) -> str:
        if self.task not in GYM_IDS:
            raise _task_error(self.task)
        return GYM_IDS[self.task]

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        kwargs: dict[str, Any] = {
            "bag": parse_bag(self.bag),
            "render_mode": self.render_mode,
            "side_views": self.side_views,
            "side_size": (self.side_height, self.side_width),
            "top_size": (self.top_height, self.top_width),
            "wrist_size": (self.wrist_height, self.wrist_width),
        }
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length
        return kwargs
