"""Chunk-level PPO on the VLA itself (``finetune.algo=ppo``): for users with many environments.

One decision is one chunk: the policy's L1 head gives the mean of the first ``replan_interval`` steps of
its normalised chunk, a learnt log standard deviation per (step, action) makes it a Gaussian whose
log-probability covers the steps executed, and TorchRL's ``MultiAction`` transform executes them in one
env step, summing their rewards (``-1`` per step until success, ManiSkill's sparse reward shifted by
TorchRL's ``RewardScaling``). TorchRL's ``ClipPPOLoss`` trains the head (``ppo.train=head``) or the whole
decoder (``decoder``: LLM, proprio projector, queries, head; LoRA adapters where the backbone is
pretrained) beside a value MLP on the simulator's state (asymmetric, as the residual's critic), with
``GAE`` over decisions (discount ``gamma ** replan_interval``). The published policy (``last/policy/vla``)
is the VLA with its mean chunk: ``rollout_eval.py checkpoint=...`` reads it like any BC policy.

On-policy learning needs many more samples than the residual (the published work reports 1.5M+ steps for
full-model PPO on a VLA); on 2 CPU cores this path is built and tested at smoke size, and the residual
(:mod:`crl.finetune.run`) is the default.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, fields
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.transforms import MultiAction, RewardScaling
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from crl import keys
from crl.finetune.agent import PRIVILEGED_KEY, mlp
from crl.finetune.env import SimulatorState
from crl.io import staged_directory
from crl.training import Callback, Collection, Trainer

__all__ = ["PPOConfig", "ChunkPPOSettings", "ChunkPPOAgent", "ChunkPPOPolicy", "chunk_env_factory", "OnPolicyBatches", "PPOCollection", "ppo_trainer",
           "SAMPLE_KEY", "EXECUTED_KEY", "PPO_TRAIN"]

SAMPLE_KEY = ("ppo", "sample")  # the sampled normalised steps, flat [R * A]: what the log-probability is of
EXECUTED_KEY = ("ppo", "chunk")  # the same steps in env units, [R, A]: what MultiAction executes
LOG_PROB_KEY = ("ppo", "sample_log_prob")
CONFIG_FILE, WEIGHTS_FILE, VLA_DIR, STATE_FILE = "ppo_config.json", "ppo.safetensors", "vla", "ppo.json"
PPO_TRAIN = ("head", "decoder")


@dataclass
class PPOConfig:
    """``finetune.ppo.*``."""

    train: str = "head"  # head: the L1 action head (and the log-std); decoder: LLM, proprio projector, queries and head
    epochs: int = 4
    minibatch: int = 64  # decisions per update
    decisions_per_batch: int = 128  # chunk decisions per collection (x replan_interval env steps)
    clip: float = 0.2
    gae_lambda: float = 0.95
    entropy_coef: float = 0.0
    init_std: float = 0.3  # the Gaussian's standard deviation at step 0, in normalised action units
    value_hidden: int = 256

    def __post_init__(self):
        if self.train not in PPO_TRAIN:
            raise ValueError(f"finetune.ppo.train={self.train!r}; expected one of {list(PPO_TRAIN)}")
        for name in ("epochs", "minibatch", "decisions_per_batch", "value_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"finetune.ppo.{name}={getattr(self, name)} must be >= 1")
        if not 0 < self.clip < 1 or not 0 <= self.gae_lambda <= 1 or not self.init_std > 0:
            raise ValueError(f"finetune.ppo.clip={self.clip} must be in (0, 1), gae_lambda={self.gae_lambda} in [0, 1], "
                             f"init_std={self.init_std} > 0")

    @property
    def updates_per_collection(self) -> int:
        return self.epochs * -(-self.decisions_per_batch // self.minibatch)

    def settings(self, *, steps: int, action_dim: int, privileged_dim: int, gamma: float) -> ChunkPPOSettings:
        return ChunkPPOSettings(steps=steps, action_dim=action_dim, privileged_dim=privileged_dim, init_std=self.init_std,
                                value_hidden=self.value_hidden, train=self.train, clip=self.clip, entropy_coef=self.entropy_coef,
                                gae_lambda=self.gae_lambda, gamma=gamma)


class _ChunkMean(TensorDictModuleBase):
    """The VLA's normalised chunk, its first ``steps`` steps flattened as the Gaussian's ``loc``, beside ``scale``."""

    def __init__(self, agent: ChunkPPOAgent):
        super().__init__()
        from crl.modules.policy import CompressorVLAPolicy

        self.policy = CompressorVLAPolicy(agent.vla)
        self.agent_log_std = agent.log_std
        self.steps = agent.config.steps
        self.in_keys, self.out_keys = self.policy.in_keys, ["loc", "scale"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.policy(tensordict.copy())
        chunk = out.get(keys.ACTION_CHUNK_NORMALIZED_KEY)[..., : self.steps, :]
        loc = chunk.reshape(*chunk.shape[:-2], -1)
        tensordict.set("loc", loc)
        tensordict.set("scale", self.agent_log_std.exp().expand_as(loc))
        return tensordict


class _Denormalise(nn.Module):
    def __init__(self, vla, steps: int):
        super().__init__()
        object.__setattr__(self, "vla", vla)  # not a submodule: the agent owns it
        self.steps = steps

    def forward(self, sample: torch.Tensor) -> torch.Tensor:
        steps = sample.reshape(*sample.shape[:-1], self.steps, -1)
        return self.vla.denormalise_actions(steps)


@dataclass
class ChunkPPOSettings:
    """What a :class:`ChunkPPOAgent` is besides its VLA: the decision's steps, the value's input size."""

    steps: int
    action_dim: int
    privileged_dim: int
    init_std: float = 0.3
    value_hidden: int = 256
    train: str = "head"
    clip: float = 0.2
    entropy_coef: float = 0.0
    gae_lambda: float = 0.95
    gamma: float = 0.97  # per env step; a decision's discount is gamma ** steps

    def differences(self, other: ChunkPPOSettings) -> list[str]:
        return [f"{f.name}: {getattr(self, f.name)} != {getattr(other, f.name)}" for f in fields(self)
                if getattr(self, f.name) != getattr(other, f.name)]


class ChunkPPOAgent(nn.Module):
    """The VLA, a log standard deviation per executed (step, action) and a value MLP on the simulator state;
    ``actor`` (TorchRL ``ProbabilisticActor`` + the step to env units), ``loss`` (``ClipPPOLoss``) and
    ``estimator`` (``GAE`` over decisions).

    Example:
        >>> agent = ChunkPPOAgent(policy.model, ChunkPPOSettings(steps=4, action_dim=4, privileged_dim=70))
    """

    def __init__(self, vla, config: ChunkPPOSettings):
        super().__init__()
        self.vla, self.config = vla, config
        self.log_std = nn.Parameter(torch.full((config.steps * config.action_dim,), float(torch.tensor(config.init_std).log())))
        self.value = mlp(config.privileged_dim, 1, config.value_hidden, 2, layer_norm=True)
        for name, param in vla.named_parameters():  # what trains: the head, or everything the decoder runs
            trainable = name.startswith("action_head.") if config.train == "head" else name in _decoder_names(vla)
            param.requires_grad_(trainable and param.requires_grad)
        self.actor = TensorDictSequential(
            ProbabilisticActor(_ChunkMean(self), in_keys=["loc", "scale"], out_keys=[SAMPLE_KEY], distribution_class=IndependentNormal,
                               return_log_prob=True, log_prob_key=LOG_PROB_KEY),
            TensorDictModule(_Denormalise(vla, config.steps), in_keys=[SAMPLE_KEY], out_keys=[EXECUTED_KEY]),
        )
        self.critic = ValueOperator(self.value, in_keys=[PRIVILEGED_KEY])
        self.loss = ClipPPOLoss(self.actor[0], self.critic, clip_epsilon=config.clip, entropy_coeff=config.entropy_coef,
                                normalize_advantage=True)
        self.loss.set_keys(action=SAMPLE_KEY, sample_log_prob=LOG_PROB_KEY)
        self.estimator = GAE(gamma=config.gamma ** config.steps, lmbda=config.gae_lambda, value_network=self.critic, average_gae=False)

    # -- persistence ------------------------------------------------------------------------------

    def save_pretrained(self, directory: str | os.PathLike, *, state_dict: dict | None = None, **_) -> Path:
        """``vla/`` (a policy directory of the mean chunk: ``from_pretrained``, ``rollout_eval.py``), the
        log-std and the value MLP (``ppo.safetensors``) and ``ppo_config.json``, atomically."""
        from safetensors.torch import save_file

        weights = state_dict if state_dict is not None else self.state_dict()
        with staged_directory(directory) as staging:
            (staging / CONFIG_FILE).write_text(json.dumps(asdict(self.config), indent=2))
            vla = {k.removeprefix("vla."): v for k, v in weights.items() if k.startswith("vla.")}
            self.vla.save_pretrained(staging / VLA_DIR, state_dict=vla)
            save_file({k: v.detach().clone().contiguous() for k, v in weights.items() if k.startswith(("log_std", "value."))},
                      str(staging / WEIGHTS_FILE))
        return Path(directory)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, **_) -> ChunkPPOAgent:
        from safetensors.torch import load_file

        from crl.modules.vla import CompressorVLA

        directory = Path(directory)
        if not (directory / CONFIG_FILE).is_file():
            raise FileNotFoundError(f"no chunk-PPO checkpoint at {directory} (expected {CONFIG_FILE} there)")
        agent = cls(CompressorVLA.from_pretrained(directory / VLA_DIR), ChunkPPOSettings(**json.loads((directory / CONFIG_FILE).read_text())))
        agent.load_state_dict(load_file(str(directory / WEIGHTS_FILE)), strict=False)  # the VLA's weights came with it
        return agent


def _decoder_names(vla) -> set[str]:
    return {f"{part}.{name}" if name else part for part, module in vla.decoder_modules().items()
            for name, _ in (module.named_parameters() if isinstance(module, nn.Module) else [("", module)])}


class ChunkPPOPolicy(TensorDictModuleBase):
    """The stochastic chunk actor as the module the training loop trains and publishes (``.model``: the agent)."""

    def __init__(self, agent: ChunkPPOAgent):
        super().__init__()
        self.model = agent
        self.in_keys, self.out_keys = agent.actor.in_keys, agent.actor.out_keys

    def forward(self, tensordict):
        return self.model.actor(tensordict)


def chunk_env_factory(task: str, policy, *, steps: int, privileged="all", seed: int | None = None, env_kwargs: dict | None = None) -> partial:
    """A picklable ``() -> env``: the task's env as ``policy`` sees it, one step = ``steps`` actions
    (TorchRL's ``MultiAction``, rewards summed), ``-1`` per step until success, the simulator state after each."""
    from crl.evaluation import policy_env_kwargs

    kwargs = dict(image_size=policy.config.vision.image_size, cameras=list(policy.config.cameras), reward_mode="sparse",
                  **policy_env_kwargs(policy, env_kwargs))
    return partial(_chunk_env, task, kwargs, steps, privileged, seed)


def _chunk_env(task: str, kwargs: dict, steps: int, privileged, seed: int | None) -> TransformedEnv:
    from crl.envs import ManiSkillEnv

    env = TransformedEnv(ManiSkillEnv(task, **kwargs), Compose(
        RewardScaling(loc=-1.0, scale=1.0),  # ManiSkill's sparse reward (1 at success) - 1, per executed step
        MultiAction(action_key=keys.ACTION_KEY, chunk_key=EXECUTED_KEY, reward_aggregation="sum"),
        InitTracker(), SimulatorState(privileged)))
    if seed is not None:
        env.set_seed(seed)
    return env


class OnPolicyBatches:
    """The last collected batch of decisions, served as ``minibatch``-sized slices of a fresh permutation
    per epoch (what PPO's epochs over one batch are)."""

    def __init__(self, minibatch: int, seed: int = 0):
        self.minibatch, self.batch, self._order, self._at = minibatch, None, None, 0
        self.generator = torch.Generator().manual_seed(seed)

    def set(self, batch: TensorDictBase) -> None:
        self.batch, self._order, self._at = batch, None, 0

    def sample(self) -> TensorDictBase:
        if self.batch is None:
            raise RuntimeError("OnPolicyBatches.sample() before any batch was collected")
        n = self.batch.shape[0]
        if self._order is None or self._at >= n:
            self._order, self._at = torch.randperm(n, generator=self.generator), 0
        index = self._order[self._at : self._at + self.minibatch]
        self._at += self.minibatch
        return self.batch[index]


class PPOCollection(Collection, Callback):
    """Before every ``ppo.updates_per_collection`` updates: one batch of decisions from the collector, its
    advantages and value targets (GAE, no gradient), as the sampler's batch; rates to the log row. Its
    counters travel with each checkpoint; a resumed run's collector starts on new scenes."""

    def __init__(self, make_collector, sampler: OnPolicyBatches, agent: ChunkPPOAgent, ppo: PPOConfig, seed: int = 0):
        self.make_collector, self.sampler, self.agent, self.seed = make_collector, sampler, agent, seed
        self.every = ppo.updates_per_collection
        self.env_steps, self.decisions, self.episodes, self.successes, self.collect_s = 0, 0, 0, 0, 0.0
        self.collector, self._iterator = None, None

    def __call__(self, trainer: Trainer) -> None:
        started = time.perf_counter()
        if self._iterator is None:
            self.collector = self.make_collector(self.seed + self.env_steps)
            self._iterator = iter(self.collector)
        self.collector.update_policy_weights_()
        batch = next(self._iterator)
        with torch.no_grad():
            batch = self.agent.estimator(batch)
        done = batch.get(("next", keys.DONE_KEY)).reshape(-1)
        success = batch.get(("next", keys.SUCCESS_KEY)).reshape(-1)
        ended, solved = int(done.sum()), int((done & success).sum())
        steps = int(-batch.get(("next", keys.REWARD_KEY)).sum() + solved)  # every executed step costs -1 but the successes' last
        self.sampler.set(batch.reshape(-1))
        elapsed = time.perf_counter() - started
        self.env_steps, self.decisions = self.env_steps + steps, self.decisions + batch.numel()
        self.episodes, self.successes, self.collect_s = self.episodes + ended, self.successes + solved, self.collect_s + elapsed
        trainer.row.update(env_steps=self.env_steps, env_steps_per_s=steps / elapsed)
        if ended:
            trainer.row["train_success"] = solved / ended

    def shutdown(self) -> None:
        if self.collector is not None:
            self.collector.shutdown()
            self.collector, self._iterator = None, None

    def extras(self):
        names = ("env_steps", "decisions", "episodes", "successes", "collect_s")

        def save(staging: Path) -> None:
            (staging / STATE_FILE).write_text(json.dumps({name: getattr(self, name) for name in names}))

        return [save]

    def on_resume(self, trainer: Trainer) -> None:
        for name, value in json.loads((trainer.last_checkpoint / STATE_FILE).read_text()).items():
            setattr(self, name, value)
        # checkpoints are taken at collection boundaries (Checkpoints(every)): the next update collects anew


def ppo_trainer(agent: ChunkPPOAgent, ppo: PPOConfig, *, factory, decisions: int, lr: float, run_dir, task: str, seed: int = 0,
                logger=None, callbacks=(), log_every: int = 10):
    """The training loop of chunk-level PPO: ``decisions`` chunk decisions collected in all; returns the
    trainer and its collection."""
    from torchrl.collectors import Collector

    from crl.training import TrainConfig

    def make_collector(at: int):
        env = factory()
        env.set_seed(at)
        return Collector(env, agent.actor, frames_per_batch=ppo.decisions_per_batch, total_frames=-1)

    sampler = OnPolicyBatches(ppo.minibatch, seed=seed)
    collection = PPOCollection(make_collector, sampler, agent, ppo, seed=seed)
    collections = -(-decisions // ppo.decisions_per_batch)
    cfg = TrainConfig(steps=collections * collection.every, batch_size=ppo.minibatch, lr=lr, weight_decay=0.0, warmup_steps=0, decay_at=1.0,
                      grad_clip=1.0, random_shift=0, log_every=log_every, eval_every=10**9, eval_episodes=0,
                      checkpoint_every=collection.every)
    from crl.training.bc import Checkpoints

    trainer = Trainer(ChunkPPOPolicy(agent), cfg, sampler=sampler, losses=[agent.loss], collect=collection,
                      callbacks=[*callbacks, collection, Checkpoints(collection.every)], run_dir=run_dir, identity={"task": task}, seed=seed,
                      logger=logger, desc="chunk PPO")
    return trainer, collection


