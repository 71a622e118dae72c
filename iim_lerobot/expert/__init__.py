"""The scripted expert: an agent that reads the privileged ``environment_state`` (never the images) and
returns the paper's macro actions. It is the demonstrator of the datasets and the oracle row of Table 1."""

from iim_lerobot.expert.expert import (
    P2_MIN_SEPARATION,
    carry_back,
    end_action,
    expert_action,
    expert_action_from_state,
    expert_adjust,
    handle_grasp,
    knot1_goal,
    knot2_goal,
    top_mask,
)

__all__ = [
    "P2_MIN_SEPARATION",
    "carry_back",
    "end_action",
    "expert_action",
    "expert_action_from_state",
    "expert_adjust",
    "handle_grasp",
    "knot1_goal",
    "knot2_goal",
    "top_mask",
]
