"""Gymnasium registration of the bag-world envs (importing this module registers them)."""

from gymnasium.envs.registration import register, registry

from iim_lerobot.envs.plastic_bag import MAX_STEPS, PlasticBagEnv

GYM_IDS = {"full": "iim/PlasticBag-v0", "adjust": "iim/PlasticBagAdjust-v0", "knot": "iim/PlasticBagKnot-v0"}

for _task, _id in GYM_IDS.items():
    if _id not in registry:
        register(
            id=_id,
            entry_point="iim_lerobot.envs.plastic_bag:PlasticBagEnv",
            max_episode_steps=MAX_STEPS[_task],
            kwargs={"task": _task},
        )

__all__ = ["GYM_IDS", "PlasticBagEnv"]
