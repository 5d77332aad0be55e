"""The expert's next action chunk from any simulator state, computed on a state-only copy of the scene.

A chunk label needs the expert's *future* actions, and those depend on how the scene responds
(the gripper closing, the cube sliding): rather than approximate that, the labeller sets a second,
render-free simulator of the same task to the state it is given and lets the expert act there for
``chunk_size`` steps. One labeller holds one extra simulator (~0.6 GB, no camera), in the same
process as the env it labels.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from crl import keys
from crl.envs.tasks import TaskSpec, get_task
from crl.experts.registry import check_expert, make_expert

__all__ = ["ExpertLabeller"]


class ExpertLabeller:
    """Label simulator states with the expert's action chunk.

    Args:
        task: a crl task name or :class:`~crl.envs.tasks.TaskSpec` (its control mode and robot are
            used for the copy).
        chunk_size: actions per label.
        expert: the expert to query (default: :func:`crl.experts.make_expert` for the task).

    ``label(state)`` returns ``("vla_action", "chunk")`` ``[chunk_size, A]`` and ``action_is_pad``
    ``[chunk_size]``: the steps after the expert reached success within the chunk are padding
    (they repeat its last action, as :class:`torchrl.envs.transforms.ActionChunkTransform` pads demo
    episodes), plus ``expert_success`` ``[1]``, whether it got there.

    Example:
        >>> labeller = ExpertLabeller("PickCube", chunk_size=8)
        >>> label = labeller.label(env._env.unwrapped.get_state_dict())  # env: any crl PickCube env
        >>> label["vla_action", "chunk"].shape
        torch.Size([8, 4])
    """

    def __init__(self, task: str | TaskSpec, chunk_size: int, *, expert=None, **env_overrides):
        from crl.envs.maniskill import ManiSkillEnv

        if chunk_size < 1:
            raise ValueError(f"chunk_size={chunk_size} must be >= 1")
        self.task = task if isinstance(task, TaskSpec) else get_task(task)
        self.chunk_size = chunk_size
        if expert is None:
            check_expert(self.task.env_id, labels=True, what="ExpertLabeller")
        self.expert = expert if expert is not None else make_expert(self.task.env_id)
        # no episode limit in the copy: a label must never be cut by the copy's own time limit
        self._copy = ManiSkillEnv(self.task, obs_mode="state", max_episode_steps=10**9, **env_overrides)
        self._sim = self._copy._env  # stepped directly: no TensorDict work per simulated step

    def label(self, state: dict) -> TensorDict:
        """The expert's chunk from ``state`` (ManiSkill ``get_state_dict()`` of a scene of this task)."""
        base = self._sim.unwrapped
        base.set_state_dict(state)
        actions, success = [], False
        while len(actions) < self.chunk_size and not success:
            action = self.expert(self._sim)
            actions.append(action)
            _, _, _, _, info = self._sim.step(self._copy._to_maniskill_action(action))  # per agent for two arms
            success = bool(info["success"].reshape(-1)[0])
        taken = len(actions)
        chunk = torch.stack(actions + [actions[-1]] * (self.chunk_size - taken)).float()  # [H, A]
        is_pad = torch.arange(self.chunk_size) >= taken
        return TensorDict(
            {keys.ACTION_CHUNK_KEY: chunk, keys.ACTION_IS_PAD_KEY: is_pad,
             "expert_success": torch.tensor([success])},
            batch_size=[],
        )

    def close(self) -> None:
        self._copy.close()
