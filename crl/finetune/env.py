"""The frozen BC policy inside the env, so that its residual is ordinary off-policy RL on that env.

:class:`FrozenBasePolicy` is a TorchRL ``Transform`` over a crl ManiSkill env (one simulator, batch
``[]``; in a multi-process collector each worker's env holds its own). At every reset and every
``replan_interval``-th step it runs the frozen Compressor-VLA once (vision tower, compressor, LLM,
head: the same computation as :func:`crl.modules.make_closed_loop_actor`'s) and keeps its chunk and
features; at every step it writes

- ``("residual", "observation")``: the mean of the compressed visual tokens, the mean of the LLM's
  hidden states at this step's action queries, the normalised proprio state, the base action and the
  step's index in the chunk (one-hot), one float vector: what the residual actor reads;
- ``("residual", "base_action")``: the base policy's action for this step (env units);
- ``reward``: ``-1`` per step until success (``reward="sparse"``; the step that succeeds gets 0 and the
  episode terminates there), or ManiSkill's ``normalized_dense`` reward minus 1 (``reward="dense"``),

and drops the frames from its output (``keep_frames=False``), so collected rows carry features, not
pixels: the replay stores them (the project's token replay). Its action is the residual
``r in [-1, 1]^A``, which becomes ``clip(base + alpha * r * half_range, low, high)`` before the simulator
steps (a component with ``r = 0`` is the base action as it is, unclipped, as the BC policy sends it). With ``r = 0`` the env acts exactly as the BC policy's closed-loop actor does.

:class:`SimulatorState` writes ``("residual", "privileged")`` beside it: the named entries of the
simulator's state (ManiSkill's ``get_state_dict()``: poses and velocities of actors and articulations),
for the critic alone.

Example:
    >>> env = residual_env("StackCube", "runs/bc/StackCube/last/policy", alpha=0.25)
    >>> env.rollout(10)["residual", "observation"].shape   # random residuals
    torch.Size([10, 290])
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, InitTracker, Transform, TransformedEnv

from crl import keys
from crl.finetune.agent import BASE_ACTION_KEY, OBSERVATION_KEY, PRIVILEGED_KEY
from crl.modules.policy import instruction_list

__all__ = ["FrozenBasePolicy", "SimulatorState", "residual_env", "residual_env_factory", "residual_sizes", "privileged_entries", "REWARDS"]

REWARDS = ("sparse", "dense")


def privileged_entries(base_env, names: Sequence[str] | str | None) -> list[tuple[str, str]]:
    """The ``(group, name)`` entries of ``base_env``'s simulator state (``get_state_dict()``:
    ``actors`` / ``articulations``) that ``names`` selects: ``"all"``, ``None`` / ``[]`` (none), or a list of
    actor / articulation names; an unknown name is an error naming the ones the scene has."""
    state = base_env._env.unwrapped.get_state_dict()
    available = [(group, name) for group in ("actors", "articulations") for name in state.get(group, {})]
    if names == "all":
        return available
    if not names:
        return []
    if isinstance(names, str):
        names = [names]
    known = {name: (group, name) for group, name in available}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"finetune.critic_state={list(names)}: {unknown} not in {base_env.task.env_id}'s simulator state; it has "
                         f"{sorted(known)} (or 'all', or [] for none)")
    return [known[n] for n in names]


class SimulatorState(Transform):
    """Writes the named entries of the simulator's state (:func:`privileged_entries`) as one float vector at
    ``("residual", "privileged")`` after every reset and step: what an asymmetric critic reads (the actor
    never does). The parent's base env must be a crl ManiSkill env in this process."""

    def __init__(self, names: Sequence[str] | str | None = "all"):
        super().__init__(in_keys=[], out_keys=[PRIVILEGED_KEY])
        self.names = names
        self._entries: list[tuple[str, str]] | None = None

    @property
    def entries(self) -> list[tuple[str, str]]:
        """The ``(group, name)`` entries read (an unknown name is refused here, on first use)."""
        if self._entries is None:
            self._entries = privileged_entries(_maniskill(self), self.names)
        return self._entries

    def _read(self) -> torch.Tensor:
        if not self.entries:
            return torch.zeros(0)
        state = _maniskill(self)._env.unwrapped.get_state_dict()
        return torch.cat([torch.as_tensor(state[group][name]).reshape(-1) for group, name in self.entries]).float()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(PRIVILEGED_KEY, self._read())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(PRIVILEGED_KEY, self._read())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[PRIVILEGED_KEY] = Unbounded((self._read().numel(),), dtype=torch.float32)
        return observation_spec


def _maniskill(transform: Transform):
    from crl.envs.maniskill import ManiSkillWrapper

    base = transform.parent.base_env if transform.parent is not None else None
    if not isinstance(base, ManiSkillWrapper):
        raise TypeError(f"{type(transform).__name__} needs a crl ManiSkill env in this process as its base env, got {type(base).__name__}")
    return base


def residual_sizes(env) -> dict:
    """``observation_dim``, ``action_dim``, ``privileged_dim`` of a residual env, from its specs: what
    :class:`~crl.finetune.ResidualConfig` needs."""
    spec = env.observation_spec
    return {"observation_dim": spec[OBSERVATION_KEY].shape[-1], "action_dim": env.action_spec.shape[-1],
            "privileged_dim": spec[PRIVILEGED_KEY].shape[-1] if PRIVILEGED_KEY in spec.keys(True) else 0}


class FrozenBasePolicy(Transform):
    """Run the frozen ``policy`` inside the env and turn the env's action into its residual; see the
    module docstring.

    Args:
        policy: a :class:`~crl.modules.CompressorVLAPolicy`, or its directory (loaded on first use, in
            the process the env lives in: what a collector's worker builds).
        alpha: the residual's bound, in units of each action dimension's half-range.
        replan_interval: steps of each chunk executed before the next re-plan (``None``: the whole chunk).
        reward: ``"sparse"`` or ``"dense"`` (see the module docstring).
        keep_frames: keep ``("observation", "image")`` in the output (evaluation recordings).
    """

    def __init__(self, policy, *, alpha: float, replan_interval: int | None = None, reward: str = "sparse", keep_frames: bool = False):
        super().__init__(in_keys=[], out_keys=[OBSERVATION_KEY, BASE_ACTION_KEY])
        if not alpha > 0:
            raise ValueError(f"finetune.alpha={alpha} must be > 0")
        if reward not in REWARDS:
            raise ValueError(f"finetune.reward={reward!r}; expected one of {list(REWARDS)}")
        self._policy, self._policy_dir = (None, Path(policy)) if isinstance(policy, (str, Path)) else (policy, None)
        self.alpha, self.replan_interval, self.reward, self.keep_frames = alpha, replan_interval, reward, keep_frames
        self._plan: dict | None = None  # the current chunk and features
        self._index = 0  # the step's index in the current chunk

    # -- the frozen policy ------------------------------------------------------------------------

    @property
    def policy(self):
        if self._policy is None:
            from crl.modules.policy import CompressorVLAPolicy

            self._policy = CompressorVLAPolicy.from_pretrained(self._policy_dir)
        if self._policy.training:
            self._policy.eval().requires_grad_(False)
        return self._policy

    @property
    def chunk_size(self) -> int:
        return self.policy.config.chunk_size

    @property
    def interval(self) -> int:
        return self.replan_interval or self.chunk_size

    def _replan(self, td: TensorDictBase) -> None:
        """One pass of the frozen policy on ``td``'s observation (what the closed-loop actor computes)."""
        model = self.policy.model
        images = {c: td.get((*keys.IMAGE_KEY, c)).unsqueeze(0) for c in model.config.cameras}
        instruction = instruction_list(td.get(keys.INSTRUCTION_KEY), 1)
        state = td.get(keys.STATE_KEY).unsqueeze(0) if model.config.proprio_dim else None
        with torch.no_grad():
            tokens, _ = model.encode(images, instruction)
            chunk, queries = model.decode(tokens, state, instruction, return_hidden=True)
        A = model.config.action_dim
        self._plan = {
            "actions": model.denormalise_actions(chunk)[0],  # [chunk, A], env units
            "visual": tokens[0].mean(0),  # [D]
            "queries": queries[0].reshape(self.chunk_size, A, -1).mean(1),  # [chunk, D]: this step's query states
            "state": model.normalise_state(state)[0] if state is not None else torch.zeros(0),
        }
        self._index = 0

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        plan, i = self._plan, self._index
        if td.get(keys.STATE_KEY, None) is not None and self.policy.model.config.proprio_dim:
            plan["state"] = self.policy.model.normalise_state(td.get(keys.STATE_KEY).unsqueeze(0))[0]
        step = torch.zeros(self.chunk_size)
        step[i] = 1.0
        base_action = plan["actions"][i]
        td.set(OBSERVATION_KEY, torch.cat([plan["visual"], plan["queries"][i], plan["state"], base_action, step]).float())
        td.set(BASE_ACTION_KEY, base_action.float())
        if not self.keep_frames:
            td = td.exclude(keys.IMAGE_KEY)
        return td

    # -- Transform API ----------------------------------------------------------------------------

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._replan(tensordict_reset)
        return self._write(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        success = next_tensordict.get(keys.SUCCESS_KEY).float()
        if self.reward == "sparse":
            next_tensordict.set(keys.REWARD_KEY, success - 1.0)
        else:  # ManiSkill's normalized_dense in [0, 1], shifted so that every step before success costs
            next_tensordict.set(keys.REWARD_KEY, next_tensordict.get(keys.REWARD_KEY) - 1.0)
        self._index += 1
        if self._index >= self.interval:
            self._replan(next_tensordict)
        return self._write(next_tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        residual = tensordict.get(keys.ACTION_KEY)
        base_action = tensordict.get(BASE_ACTION_KEY)
        spec = self.parent.base_env.full_action_spec[keys.ACTION_KEY]
        low, high = spec.space.low, spec.space.high
        action = base_action + self.alpha * residual.clamp(-1, 1) * (high - low) / 2
        # the base action alone is left as it is (r = 0 must be the BC policy, even beyond the bounds)
        action = torch.where(residual == 0, base_action, torch.maximum(torch.minimum(action, high), low))
        return tensordict.set(keys.ACTION_KEY, action)

    def transform_action_spec(self, action_spec):
        A = action_spec.shape[-1]
        return Bounded(-torch.ones(A), torch.ones(A), shape=action_spec.shape, dtype=torch.float32, device=action_spec.device)

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = input_spec.clone()
        action = input_spec["full_action_spec", keys.ACTION_KEY]
        input_spec["full_action_spec", keys.ACTION_KEY] = self.transform_action_spec(action)
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        config = self.policy.model.config
        width = 2 * config.llm.hidden_size + config.proprio_dim + config.action_dim + config.chunk_size
        observation_spec[OBSERVATION_KEY] = Unbounded((width,), dtype=torch.float32)
        observation_spec[BASE_ACTION_KEY] = Unbounded((config.action_dim,), dtype=torch.float32)
        if not self.keep_frames:
            del observation_spec[keys.IMAGE_KEY]
        return observation_spec


def residual_env(task: str, policy, *, alpha: float, replan_interval: int | None = None, privileged="all", reward: str = "sparse",
                 keep_frames: bool = False, expert: bool = False, seed: int | None = None, env_kwargs: dict | None = None) -> TransformedEnv:
    """The task's env (cameras, views and proprio of ``policy``, terminating at success) with
    ``InitTracker`` and :class:`FrozenBasePolicy` (``expert``: the expert's labels too, for
    :class:`~crl.finetune.run.ExpertResidual`)."""
    return residual_env_factory(task, policy, alpha=alpha, replan_interval=replan_interval, privileged=privileged, reward=reward,
                                keep_frames=keep_frames, expert=expert, seed=seed, env_kwargs=env_kwargs)()


def residual_env_factory(task: str, policy, *, alpha: float, replan_interval: int | None = None, privileged="all",
                         reward: str = "sparse", keep_frames: bool = False, expert: bool = False, seed: int | None = None,
                         env_kwargs: dict | None = None) -> partial:
    """A picklable ``() -> env`` of :func:`residual_env` (``policy``: its directory, for worker processes)."""
    from crl.evaluation import policy_env_kwargs
    from crl.modules.policy import CompressorVLAPolicy

    loaded = policy if not isinstance(policy, (str, Path)) else CompressorVLAPolicy.from_pretrained(policy)
    kwargs = dict(image_size=loaded.config.vision.image_size, cameras=list(loaded.config.cameras),
                  **policy_env_kwargs(loaded, env_kwargs))
    if reward == "dense":
        kwargs["reward_mode"] = "normalized_dense"
    transform = dict(alpha=alpha, replan_interval=replan_interval, reward=reward, keep_frames=keep_frames)
    return partial(_residual_env, task, policy, kwargs, transform, privileged, seed,
                   expert_chunk=loaded.config.chunk_size if expert else None)


def _residual_env(task: str, policy, kwargs: dict, transform: dict, privileged, seed: int | None, *,
                  expert_chunk: int | None = None) -> TransformedEnv:
    """``expert_chunk``: the length of the expert's labelled chunks (the demo episodes' env); ``None``: no expert."""
    from crl.envs import ManiSkillEnv
    from crl.experts import ExpertLabels

    labels = [ExpertLabels(expert_chunk)] if expert_chunk is not None else []
    env = TransformedEnv(ManiSkillEnv(task, **kwargs),
                         Compose(InitTracker(), *labels, SimulatorState(privileged), FrozenBasePolicy(policy, **transform)))
    if seed is not None:
        env.set_seed(seed)
    return env
