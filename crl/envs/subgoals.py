"""Subgoal flags for tasks whose ManiSkill ``evaluate()`` reports success alone.

Evaluation reports how many episodes reached each boolean ``info`` entry (``episode_flags``);
ManiSkill's PickCube and StackCube name their stages there (``is_grasped``, ``is_cubeA_on_cubeB``),
PegInsertionSide does not: its stages live in its dense reward only. :data:`SUBGOALS` computes
them from the same ground truth, so a failing policy's report says how far it got.
"""

from __future__ import annotations

from typing import Callable

import torch

__all__ = ["SUBGOALS", "peg_insertion_subgoals"]


def peg_insertion_subgoals(base) -> dict[str, torch.Tensor]:
    """PegInsertionSide's dense-reward stages as flags (ManiSkill's definitions and thresholds):

    - ``is_peg_grasped``: the gripper holds the peg (``is_grasping`` within 20 degrees);
    - ``is_peg_pre_inserted``: held, with both the peg's head and its centre within 1 cm of the
      hole's axis (the reward's "pre_inserted": lined up, only the push left).
    """
    grasped = base.agent.is_grasping(base.peg, max_angle=20)
    goal = base.goal_pose.inv()
    head_off_axis = torch.linalg.norm((goal * base.peg_head_pose).p[:, 1:], dim=1)
    centre_off_axis = torch.linalg.norm((goal * base.peg.pose).p[:, 1:], dim=1)
    return {"is_peg_grasped": grasped, "is_peg_pre_inserted": grasped & (head_off_axis < 0.01) & (centre_off_axis < 0.01)}


#: ManiSkill id -> a function of the unwrapped env returning more ``info`` flags, each ``(num_envs,)`` bool
SUBGOALS: dict[str, Callable[[object], dict[str, torch.Tensor]]] = {"PegInsertionSide-v1": peg_insertion_subgoals}
