"""The expert as TorchRL pieces: a transform that labels every observation with the expert's chunk,
and a module that lets the expert act instead of the policy with probability beta (DAgger's mixing).

Compose them with any crl env and collector::

    env = TransformedEnv(ManiSkillEnv("PickCube", image_size=64), Compose(InitTracker(), ExpertLabels(chunk_size=8)))
    actor = ExpertMixer.chunked_actor(policy, ExpertMixer(beta=0.5))
    collector = Collector(env, actor, frames_per_batch=500, total_frames=-1)

Every collected row then carries ``("expert", "chunk")`` and ``("expert", "action_is_pad")`` for the
state it was observed in, whoever acted.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform

from crl import keys
from crl.experts.labeller import ExpertLabeller, scene_state

__all__ = ["ExpertLabels", "ExpertMixer"]


class ExpertLabels(Transform):
    """Writes the expert's action chunk for the current simulator state into every reset and step output.

    Args:
        chunk_size: actions per label (the policy's chunk).
        expert: the expert (default: the task's, :func:`crl.experts.make_expert`).

    The parent's base env must be a :class:`crl.envs.ManiSkillWrapper` in this process: the
    labeller reads its simulator state (:func:`~crl.experts.labeller.scene_state`) and replays the expert on a
    render-free copy of the scene built on first use (:class:`ExpertLabeller`). In a
    multi-process env, put the transform inside each worker's env.
    """

    def __init__(self, chunk_size: int, expert=None):
        super().__init__(in_keys=[], out_keys=[keys.EXPERT_CHUNK_KEY, keys.EXPERT_IS_PAD_KEY])
        if chunk_size < 1:
            raise ValueError(f"chunk_size={chunk_size} must be >= 1")
        self.chunk_size, self.expert = chunk_size, expert
        self._labeller: ExpertLabeller | None = None

    def _simulator(self):
        from crl.envs.maniskill import ManiSkillWrapper

        base = self.parent.base_env if self.parent is not None else None
        if not isinstance(base, ManiSkillWrapper):
            raise TypeError(f"ExpertLabels needs a crl ManiSkill env in this process as its base env, got {type(base).__name__}")
        if self._labeller is None:
            self._labeller = ExpertLabeller(base.task, self.chunk_size, expert=self.expert)
        return base._env.unwrapped

    def _label(self, out: TensorDictBase) -> TensorDictBase:
        simulator = self._simulator()  # builds the labeller on first use
        label = self._labeller.label(scene_state(simulator))
        out.set(keys.EXPERT_CHUNK_KEY, label[keys.ACTION_CHUNK_KEY])
        out.set(keys.EXPERT_IS_PAD_KEY, label[keys.ACTION_IS_PAD_KEY])
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._label(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._label(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_dim = self.parent.full_action_spec[keys.ACTION_KEY].shape[-1]
        batch = observation_spec.shape
        observation_spec[keys.EXPERT_CHUNK_KEY] = Unbounded((*batch, self.chunk_size, action_dim), dtype=torch.float32)
        observation_spec[keys.EXPERT_IS_PAD_KEY] = Categorical(2, (*batch, self.chunk_size), dtype=torch.bool)
        return observation_spec

    def close(self) -> None:
        if self._labeller is not None:
            self._labeller.close()
            self._labeller = None


class ExpertMixer(TensorDictModuleBase):
    """With probability ``beta``, replace the policy's chunk with the expert's label (per call, i.e. per
    re-plan under a chunked actor); writes ``("expert", "acted_chunk")``, which the chunked actor
    slices into ``("expert", "acted")`` at each step.

    Put it after the policy inside the chunked actor (:meth:`chunked_actor`), so the chunk it picks
    is the one executed. ``beta`` can be changed between collector batches (DAgger decays it).
    """

    def __init__(self, beta: float = 0.0, *, seed: int = 0):
        super().__init__()
        self.in_keys = [keys.ACTION_CHUNK_KEY, keys.EXPERT_CHUNK_KEY]
        self.out_keys = [keys.ACTION_CHUNK_KEY, keys.ACTION_KEY, keys.EXPERT_ACTED_CHUNK_KEY]
        # a buffer, not a float: a multi-process collector's weight sync carries it to its workers
        self.register_buffer("_beta", torch.zeros(()))
        self.beta = beta
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def beta(self) -> float:
        return float(self._beta)

    @beta.setter
    def beta(self, value: float) -> None:
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"beta={value} must be in [0, 1]: the probability that the expert acts")
        self._beta.fill_(float(value))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        policy, expert = tensordict.get(keys.ACTION_CHUNK_KEY), tensordict.get(keys.EXPERT_CHUNK_KEY, None)
        if expert is None:
            raise KeyError(f"ExpertMixer needs {keys.EXPERT_CHUNK_KEY!r}: add ExpertLabels to the env's transforms")
        batch = tensordict.batch_size
        acted = torch.rand(batch, generator=self.generator) < self.beta  # [*batch]
        chunk = torch.where(acted[..., None, None], expert.to(policy.dtype), policy)
        tensordict.set(keys.ACTION_CHUNK_KEY, chunk)
        tensordict.set(keys.ACTION_KEY, chunk[..., 0, :])
        horizon = chunk.shape[-2]
        tensordict.set(keys.EXPERT_ACTED_CHUNK_KEY, acted[..., None, None].expand(*batch, horizon, 1))
        return tensordict

    @staticmethod
    def chunked_actor(policy, mixer: ExpertMixer, replan_interval: int | None = None):
        """``policy`` then ``mixer``, executed chunk by chunk (:func:`crl.modules.make_closed_loop_actor`)."""
        from tensordict.nn import TensorDictSequential

        from crl.modules.policy import ChunkedActor

        return ChunkedActor(
            TensorDictSequential(policy, mixer), n_steps=policy.config.chunk_size, replan_interval=replan_interval,
            action_keys=[keys.ACTION_KEY, keys.EXPERT_ACTED_KEY], chunk_keys=[keys.ACTION_CHUNK_KEY, keys.EXPERT_ACTED_CHUNK_KEY],
        )
