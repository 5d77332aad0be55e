"""The expert's next action chunk from any simulator state, computed on a state-only copy of the scene.

A chunk label needs the expert's *future* actions, and those depend on how the scene responds
(the gripper closing, the cube sliding): rather than approximate that, the labeller sets a second,
render-free simulator of the same task to the state it is given and lets the expert act there for
``chunk_size`` steps. One labeller holds one extra simulator (~0.6 GB, no camera), in the same
process as the env it labels.

ManiSkill's ``get_state_dict`` carries poses and joint states, not what a task builds at reset nor
what a controller remembers. :func:`scene_state` adds both where a copy needs them: the episode's
seed, from which a task that rebuilds its objects at every reset (PegInsertionSide: a new peg and box
each episode) builds them again on the copy, and the arm controllers' last targets, which an expert
may read (PegInsertionSide's corrects the hand's sag under the peg from it).
"""

from __future__ import annotations

import torch
from mani_skill.utils.structs import Pose
from tensordict import TensorDict

from crl import keys
from crl.envs.tasks import TaskSpec, get_task
from crl.experts.registry import check_expert, make_expert

__all__ = ["ExpertLabeller", "scene_state"]

#: keys :func:`scene_state` adds to a ManiSkill state dict
EPISODE_SEED, CONTROLLER_TARGETS = "crl_episode_seed", "crl_controller_targets"


def _controllers(base):
    """``(name, controller)`` for every agent's sub-controllers (``arm``, ``gripper``; ``0/arm`` ... with two arms)."""
    agents = getattr(base.agent, "agents", None)
    if agents is None:
        return list(base.agent.controller.controllers.items())
    return [(f"{i}/{uid}", c) for i, agent in enumerate(agents) for uid, c in agent.controller.controllers.items()]


def scene_state(base) -> dict:
    """``base.get_state_dict()`` (``base``: an unwrapped ManiSkill env) plus what a copy of its scene needs
    besides: the episode's seed and the controllers' last targets. :meth:`ExpertLabeller.label` takes it."""
    state = dict(base.get_state_dict())
    state[EPISODE_SEED] = int(base._episode_seed[0])
    state[CONTROLLER_TARGETS] = {name: c._target_pose.raw_pose.clone() for name, c in _controllers(base)
                                 if getattr(c, "_target_pose", None) is not None}
    return state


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
        >>> label = labeller.label(scene_state(env._env.unwrapped))  # env: any crl PickCube env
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
            check_expert(self.task.env_id, what="ExpertLabeller")
        self.expert = expert if expert is not None else make_expert(self.task.env_id)
        # no episode limit in the copy: a label must never be cut by the copy's own time limit
        self._copy = ManiSkillEnv(self.task, obs_mode="state", max_episode_steps=10**9, **env_overrides)
        self._sim = self._copy._env  # stepped directly: no TensorDict work per simulated step
        # a task that builds new objects at every reset (reconfiguration) needs the episode's seed to build them again
        self.rebuilds_scene = self._sim.unwrapped.reconfiguration_freq != 0
        self._seed: int | None = None  # the episode whose objects the copy holds

    def label(self, state: dict) -> TensorDict:
        """The expert's chunk from ``state``: :func:`scene_state` of a scene of this task, or, for a task
        that keeps its objects across resets, ManiSkill's ``get_state_dict()`` alone."""
        state = dict(state)
        seed, targets = state.pop(EPISODE_SEED, None), state.pop(CONTROLLER_TARGETS, {})
        if self.rebuilds_scene and seed is None:
            raise ValueError(f"{self.task.env_id} builds new objects at every reset: label scene_state(env), which carries "
                             f"the episode's seed, not get_state_dict() alone (got keys {sorted(state)})")
        if self.rebuilds_scene and seed != self._seed:
            self._sim.reset(seed=seed)  # the same objects as the live episode (ManiSkill draws them from its seed)
            self._seed = seed
        base = self._sim.unwrapped
        base.set_state_dict(state)
        for name, controller in _controllers(base):  # the live targets; none given: at the hand, as after a reset
            if hasattr(controller, "_target_pose"):
                controller._target_pose = Pose.create(targets[name].clone()) if name in targets else controller.ee_pose_at_base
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
