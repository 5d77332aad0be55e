"""Residual RL fine-tuning as a phase of the training loop: collect, store features, update the actor-critic.

:func:`residual_trainer` composes a :class:`~crl.training.Trainer` from

- the :class:`~crl.finetune.ResidualPolicy` it trains and publishes (actor + critics + entropy
  coefficient in one :class:`~crl.finetune.ResidualAgent`), and its loss, TorchRL's ``SACLoss`` behind
  :class:`ResidualLoss` (the actor and temperature wait ``critic_warmup`` updates while the critics learn
  the values of the initial residual: the base policy with the actor's exploration noise; optionally
  TD3+BC's anchor on the actor, ``bc_weight``);
- :class:`ResidualReplay`: online rows in a TorchRL buffer (features, not frames: a row is ~1.5 KB) and,
  optionally, rows of the expert acting through the same env (``demo_episodes``), a fixed share of every
  batch (``demo_share``, RLPD's 50/50 by default where there are demos);
- :class:`ResidualCollection`: a TorchRL collector (``MultiSyncCollector`` over ``collectors`` simulator
  processes) with the stochastic actor, TorchRL's ``MultiStep`` for n-step returns, the rates logged;
- callbacks: the target critics' soft update (TorchRL's ``SoftUpdate``), evaluation of the deterministic
  actor on held-out seeds, and checkpoints holding the buffer and the env steps reached, so that a killed
  run resumes with what it had collected.

``updates per env step`` is ``utd``: the loop collects ``learning_starts`` env steps first, then
``frames_per_batch`` steps before every ``frames_per_batch * utd`` updates, ``env_steps`` in all.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, set_interaction_type
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer
from torchrl.data.postprocs import MultiStep
from torchrl.objectives import SoftUpdate
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

from crl import keys
from crl.finetune.agent import BASE_ACTION_KEY, OBSERVATION_KEY, PRIVILEGED_KEY, ResidualAgent, ResidualConfig, ResidualPolicy, critic_values
from crl.finetune.env import REWARDS
from crl.training import Callback, Collection, TrainConfig, Trainer
from crl.training.bc import Checkpoints

__all__ = ["FinetuneConfig", "ResidualReplay", "ResidualCollection", "ResidualLoss", "TargetUpdate", "ResidualEvaluation",
           "ExpertResidual", "residual_trainer", "evaluate_residual", "ALGOS", "ROW_KEYS"]

ALGOS = ("sac", "ppo")  # sac: the residual (the default); ppo: chunk-level PPO on the VLA itself (crl.finetune.ppo)
BUFFER_DIR, STATE_FILE, VALIDATION_FILE = "replay", "finetune.json", "validation.json"
DEMO_SEED_BASE = 3_000_000  # the expert's episodes through the residual env (evaluation: 1,000,000 up; validation: 2,000,000 up)
#: what a replay row keeps: the actor's and critic's inputs now and n steps on, the residual taken, the n-step reward
ROW_KEYS = [OBSERVATION_KEY, PRIVILEGED_KEY, keys.ACTION_KEY, ("next", *OBSERVATION_KEY), ("next", *PRIVILEGED_KEY),
            ("next", keys.REWARD_KEY), ("next", keys.DONE_KEY), ("next", keys.TERMINATED_KEY), "steps_to_next_obs"]


@dataclass
class FinetuneConfig:
    """``finetune.*`` in ``configs/finetune.yaml``."""

    algo: str = "sac"
    alpha: float = 0.25  # the residual's bound, a fraction of each action dimension's half-range
    reward: str = "sparse"  # sparse: -1 per step until success (terminates there); dense: ManiSkill's normalized_dense - 1
    critic_state: object = "all"  # the simulator entries the critic reads: all, [] (none) or actor / articulation names
    env_steps: int = 80_000  # env steps collected (demo episodes aside)
    frames_per_batch: int = 200  # env steps per collection, over all collectors
    utd: float = 1.0  # updates per env step
    learning_starts: int = 2_000  # env steps collected before the first update (part of env_steps)
    critic_warmup: int = 2_000  # updates of the critics alone before the actor and temperature move
    bc_weight: float = 1.0  # > 0: TD3+BC's anchor on the actor (ResidualLoss): its residual pulled towards the rows'
    q_weight: float = 2.5  # ... and its SAC term normalised by its mean |value| times this (TD3+BC's alpha)
    batch_size: int = 256
    lr: float = 3e-4
    gamma: float = 0.97
    n_step: int = 3
    tau: float = 0.005  # the target critics' soft-update rate
    capacity: int = 200_000
    demo_episodes: int = 40  # episodes of the expert acting through the residual env (its action projected into the bound)
    demo_share: float = 0.5  # the share of every batch from those rows, where there are any
    demo_cache: bool = True  # keep those rows under data.dir/residual_demos/ and reuse them (crl.finetune.job.demo_cache_dir)
    hidden: int = 256
    layers: int = 2
    critics: int = 2
    init_std: float = 0.05  # benchmarks/results/residual_exploration-StackCube.json: 0.5 cut the collection to 20%
    learn_std: bool = False  # True: SAC's learnt scale (it grew 0.05 -> 1.2 in 500 updates: docs/experiments/2026-12-25-residual-finetune.md)
    entropy_init: float = 0.001
    collectors: int = 2
    eval_every: int = 20_000  # updates between evaluations on the validation seeds
    eval_episodes: int = 20
    checkpoint_every: int = 2_500  # updates
    log_every: int = 50
    seed: int = 0
    ppo: object = None  # algo=ppo: crl.finetune.ppo.PPOConfig's fields (a dict from the config)

    def __post_init__(self):
        from crl.finetune.ppo import PPOConfig

        if self.algo not in ALGOS:
            raise ValueError(f"finetune.algo={self.algo!r}; expected one of {list(ALGOS)}")
        if not isinstance(self.ppo, PPOConfig):
            known = {f.name for f in fields(PPOConfig)}
            unknown = sorted(set(self.ppo or {}) - known)
            if unknown:
                raise ValueError(f"unknown finetune.ppo setting(s) {unknown}; known: {sorted(known)}")
            self.ppo = PPOConfig(**(self.ppo or {}))
        if not self.alpha > 0:
            raise ValueError(f"finetune.alpha={self.alpha} must be > 0: the residual's bound (a fraction of each action's half-range)")
        if self.reward not in REWARDS:
            raise ValueError(f"finetune.reward={self.reward!r}; expected one of {list(REWARDS)}")
        for name in ("env_steps", "frames_per_batch", "batch_size", "n_step", "capacity", "collectors", "eval_every",
                     "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"finetune.{name}={getattr(self, name)} must be >= 1")
        if self.frames_per_batch % self.collectors:
            raise ValueError(f"finetune.frames_per_batch={self.frames_per_batch} must be divisible by finetune.collectors={self.collectors}")
        if not self.utd > 0 or self.frames_per_batch * self.utd < 1 or (self.frames_per_batch * self.utd) % 1:
            raise ValueError(f"finetune.utd={self.utd}: frames_per_batch x utd = {self.frames_per_batch * self.utd} must be a whole "
                             "number >= 1 (the updates between two collections)")
        if self.learning_starts < 0 or self.critic_warmup < 0 or self.demo_episodes < 0 or self.eval_episodes < 0:
            raise ValueError("finetune.learning_starts, critic_warmup, demo_episodes and eval_episodes must be >= 0")
        if self.bc_weight < 0 or not self.q_weight > 0:
            raise ValueError(f"finetune.bc_weight={self.bc_weight} must be >= 0 and finetune.q_weight={self.q_weight} > 0")
        if not 0.0 <= self.demo_share < 1.0:
            raise ValueError(f"finetune.demo_share={self.demo_share} must be in [0, 1)")
        if not 0.0 < self.tau <= 1.0 or not 0.0 < self.gamma < 1.0 or not self.lr > 0:
            raise ValueError(f"finetune.tau={self.tau} must be in (0, 1], gamma={self.gamma} in (0, 1), lr={self.lr} > 0")

    @property
    def first_collection(self) -> int:
        """Env steps of the first collection: ``learning_starts`` (at least one batch), in whole batches."""
        return max(1, -(-self.learning_starts // self.frames_per_batch)) * self.frames_per_batch

    @property
    def collections(self) -> int:
        """Collections in the run: the first, then one batch each until ``env_steps`` (rounded up to whole batches)."""
        return 1 + max(0, -(-(self.env_steps - self.first_collection) // self.frames_per_batch))

    @property
    def updates(self) -> int:
        """Updates in the run: ``updates_per_collection`` after each collection (``utd`` per env step beyond the first)."""
        return self.collections * self.updates_per_collection

    @property
    def updates_per_collection(self) -> int:
        return int(self.frames_per_batch * self.utd)

    def train_config(self) -> TrainConfig:
        """The loop's settings: constant ``lr``, no weight decay, a loose clip (the losses' scales differ)."""
        return TrainConfig(steps=self.updates, batch_size=self.batch_size, lr=self.lr, weight_decay=0.0, warmup_steps=0, decay_at=1.0,
                           grad_clip=100.0, random_shift=0, log_every=self.log_every, eval_every=self.eval_every,
                           eval_episodes=self.eval_episodes, checkpoint_every=self.checkpoint_every)

    def residual_config(self, sizes: dict, *, replan_interval: int | None, privileged: list[str], base: str) -> ResidualConfig:
        return ResidualConfig(**sizes, alpha=self.alpha, hidden=self.hidden, layers=self.layers, critics=self.critics,
                              init_std=self.init_std, learn_std=self.learn_std, gamma=self.gamma, entropy_init=self.entropy_init,
                              replan_interval=replan_interval, privileged=privileged, base=base)


class ResidualReplay:
    """Online rows (a TorchRL buffer, oldest evicted first) and demo rows (kept), a fixed ``demo_share``
    of every batch from the demos where there are any."""

    def __init__(self, capacity: int, batch_size: int, *, demo_share: float = 0.0, seed: int = 0):
        self.online = ReplayBuffer(storage=LazyTensorStorage(capacity), sampler=RandomSampler())
        self.demos = ReplayBuffer(storage=LazyTensorStorage(capacity), sampler=RandomSampler())
        self.batch_size, self.demo_share = batch_size, demo_share
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.online) + len(self.demos)

    def sample(self) -> TensorDictBase:
        if not len(self.online):
            raise RuntimeError("ResidualReplay.sample() before any online row was collected")
        n_demo = 0
        if len(self.demos) and self.demo_share:
            n_demo = int(torch.binomial(torch.tensor(float(self.batch_size)), torch.tensor(self.demo_share), generator=self.generator))
        parts = [self.online.sample(self.batch_size - n_demo)] + ([self.demos.sample(n_demo)] if n_demo else [])
        batch = torch.cat(parts) if len(parts) > 1 else parts[0]
        demo = torch.zeros(batch.shape[0], dtype=torch.bool)
        demo[batch.shape[0] - n_demo:] = True
        return batch.set(keys.DEMO_ROW_KEY, demo)  # which rows are the demos' (the losses ignore it; their statistics split by it)

    def dumps(self, path: Path) -> None:
        """The rows held (not the whole pre-allocated storage) as memory-mapped tensors, and each writer's cursor."""
        for name in ("online", "demos"):
            buffer, target = getattr(self, name), Path(path) / name
            target.mkdir(parents=True, exist_ok=True)
            if len(buffer):
                buffer.storage[: len(buffer)].memmap(target / "rows")
                (target / "cursor.json").write_text(json.dumps({"cursor": int(buffer.writer._cursor)}))

    def loads(self, path: Path) -> None:
        from tensordict import TensorDict

        for name in ("online", "demos"):
            source = Path(path) / name
            if (source / "rows").is_dir():
                buffer = getattr(self, name)
                buffer.extend(TensorDict.load_memmap(source / "rows").clone())
                buffer.writer._cursor = json.loads((source / "cursor.json").read_text())["cursor"]


def transitions(batch: TensorDictBase, multistep: MultiStep | None) -> TensorDictBase:
    """A collector's ``[envs, T]`` (or ``[T]``) batch as flat replay rows with n-step rewards and targets."""
    if batch.ndim == 1:
        batch = batch.unsqueeze(0)
    if multistep is None:
        batch.set("steps_to_next_obs", torch.ones(*batch.shape, 1, dtype=torch.int64))
        return batch.select(*ROW_KEYS).reshape(-1)
    flags = {key: batch.get(("next", key)).clone() for key in (keys.DONE_KEY, keys.TERMINATED_KEY)}
    batch = multistep(batch.clone(False))
    # MultiStep moves the next observation up to n steps on but leaves the done flags at step t's: a row k < n steps
    # before a success would bootstrap from the terminal state. Its flags are those of the step its next observation
    # follows, t + steps_to_next_obs - 1.
    steps = batch.get("steps_to_next_obs").reshape(*batch.shape)
    last = (torch.arange(batch.shape[-1]) + steps - 1).clamp_max(batch.shape[-1] - 1)
    for key, flag in flags.items():
        batch.set(("next", key), flag.gather(1, last.unsqueeze(-1)))
    return batch.select(*ROW_KEYS).reshape(-1)


class ExpertResidual(TensorDictModuleBase):
    """The expert as a residual actor: its next action ``(expert - base) / (alpha * half_range)``,
    clipped to ``[-1, 1]``: what the expert would do within the residual's bound (the env needs
    :class:`~crl.experts.ExpertLabels` before :class:`~crl.finetune.env.FrozenBasePolicy`)."""

    def __init__(self, alpha: float, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.in_keys, self.out_keys = [keys.EXPERT_CHUNK_KEY, BASE_ACTION_KEY], [keys.ACTION_KEY]
        self.alpha, self.half = alpha, (high - low) / 2

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        expert = tensordict.get(keys.EXPERT_CHUNK_KEY)[..., 0, :]
        residual = (expert - tensordict.get(BASE_ACTION_KEY)) / (self.alpha * self.half)
        return tensordict.set(keys.ACTION_KEY, residual.clamp(-1, 1))


class ResidualLoss(torch.nn.Module):
    """The SAC loss, with ``loss_actor`` and ``loss_alpha`` left out while ``warming`` (the first
    ``critic_warmup`` updates: :class:`TargetUpdate` sets it from the loop's step), and optionally
    TD3+BC's anchor on the actor (Fujimoto & Gu, 2021):

    with ``bc_weight > 0`` the actor's SAC term is divided by its batch's mean absolute value and scaled by
    ``q_weight`` (so that the critics' scale does not set the step), and ``loss_residual_bc`` adds
    ``bc_weight * |tanh(loc) - a|^2``: the deterministic residual pulled towards the rows' own residual,
    the behaviour's (about the actor's own recent mean) on online rows and the expert's on demo rows. It
    keeps the actor where the critics have data, which their extrapolation alone does not.

    With a fixed temperature (``learn_std`` false: ``SACLoss(fixed_alpha=True)``) ``loss_alpha`` is left out always.
    """

    def __init__(self, loss, *, actor_params=None, bc_weight: float = 0.0, q_weight: float = 2.5):
        super().__init__()
        if bc_weight < 0 or not q_weight > 0:
            raise ValueError(f"finetune.bc_weight={bc_weight} must be >= 0 and finetune.q_weight={q_weight} > 0")
        if bc_weight and actor_params is None:
            raise ValueError("ResidualLoss(bc_weight > 0) needs the actor's loc / scale module (actor_params)")
        self.loss, self.warming = loss, True
        self.bc_weight, self.q_weight = bc_weight, q_weight
        self.stats: dict[str, float] = {}  # the last batch's entropy, mean |residual| and scale: TargetUpdate logs them
        self._actor_params = [actor_params]  # a list: the module is the agent's, registered there, not here
        self.last_batch: TensorDictBase | None = None

    def forward(self, batch: TensorDictBase):
        out = self.loss(batch)
        self.stats = {"entropy": float(out.get("entropy").detach())} if "entropy" in out.keys() else {}
        self.last_batch = batch  # the critics' values of it are computed when a row is logged (TargetUpdate)
        if self.loss.fixed_alpha:  # a fixed temperature (learn_std false): nothing to learn, nothing to log
            out = out.exclude("loss_alpha")
        if self.warming:
            return out.exclude("loss_actor", "loss_alpha")
        if self._actor_params[0] is not None:
            with torch.set_grad_enabled(torch.is_grad_enabled() and bool(self.bc_weight)):  # for the statistics alone: no graph
                params = self._actor_params[0](batch.select(*self._actor_params[0].in_keys).copy())
            residual = params.get("loc").tanh()  # the deterministic residual
            self.stats.update(residual_abs=float(residual.detach().abs().mean()), residual_scale=float(params.get("scale").detach().mean()))
            if self.bc_weight:
                out.set("loss_actor", self.q_weight * out.get("loss_actor") / out.get("loss_actor").detach().abs().clamp_min(1e-6))
                out.set("loss_residual_bc", self.bc_weight * (residual - batch.get(keys.ACTION_KEY)).pow(2).sum(-1).mean())
        return out

    @torch.no_grad()
    def values(self, batch: TensorDictBase) -> dict[str, float]:
        """The critics' value (their minimum) of the rows' own actions, averaged over the online rows (``q_online``)
        and over the demo rows (``q_demo``, where the batch has any): whether the critics tell the expert's success
        from the policy's rows, which a -1-per-step reward leaves them to learn."""
        value = critic_values(self.loss, batch)
        demo = batch.get(keys.DEMO_ROW_KEY, None)
        if demo is None:
            return {"q_online": float(value.mean())}
        return {"q_online": float(value[~demo].mean()) if (~demo).any() else float("nan"),
                **({"q_demo": float(value[demo].mean())} if demo.any() else {})}


class TargetUpdate(Callback):
    """After every update: the target critics' soft update and the end of the critic warm-up; before the
    weights of a logged update move, its batch's SAC entries (temperature, entropy, the residual's size, the
    critics' values of the online and demo rows) into that update's log row."""

    def __init__(self, loss: ResidualLoss, tau: float, critic_warmup: int):
        self.loss, self.critic_warmup = loss, critic_warmup
        self.updater = SoftUpdate(loss.loss, tau=tau)

    def after_backward(self, trainer: Trainer, batch: TensorDictBase) -> None:
        if (trainer.step + 1) % trainer.cfg.log_every == 0:  # the update being taken writes a row (Trainer.logs_now)
            trainer.row["entropy_coef"] = float(self.loss.loss.log_alpha.detach().exp())
            trainer.row.update(self.loss.stats)
            if self.loss.last_batch is not None:
                trainer.row.update(self.loss.values(self.loss.last_batch))

    def after_update(self, trainer: Trainer) -> None:
        self.updater.step()
        self.loss.warming = trainer.step < self.critic_warmup

    def on_resume(self, trainer: Trainer) -> None:
        self.loss.warming = trainer.step < self.critic_warmup


class ResidualCollection(Collection, Callback):
    """Before every ``every``-th update: ``frames`` env steps with the stochastic actor into the
    replay (the first call collects ``learning_starts`` at least); the rates and the episodes that
    ended in the batch (success, length) go to the next log row. Its state (env steps, episodes) is
    saved with each checkpoint beside the buffer."""

    def __init__(self, make_collector, replay: ResidualReplay, cfg: FinetuneConfig, multistep: MultiStep | None):
        self.make_collector, self.replay, self.cfg, self.multistep = make_collector, replay, cfg, multistep
        self.collector = None
        self.every = cfg.updates_per_collection
        self.env_steps, self.episodes, self.successes, self.collect_s = 0, 0, 0, 0.0
        self.curve: list[dict] = []  # per collection: env steps, episodes ended, their success
        self._iterator = None

    def __call__(self, trainer: Trainer) -> None:
        started, frames, ended, solved = time.perf_counter(), 0, 0, 0  # the collectors' start-up counts as collection
        if self._iterator is None:  # seeded past the scenes of the env steps already collected (a resumed run sees new ones)
            self.collector = self.make_collector(self.cfg.seed + self.env_steps)
            self._iterator = iter(self.collector)
        self.collector.update_policy_weights_()
        target = self.cfg.first_collection if not self.env_steps else self.cfg.frames_per_batch
        while frames < target:
            batch = next(self._iterator)
            done = batch.get(("next", keys.DONE_KEY)).reshape(-1)
            success = batch.get(("next", keys.SUCCESS_KEY)).reshape(-1)
            ended, solved = ended + int(done.sum()), solved + int((done & success).sum())
            self.replay.online.extend(transitions(batch, self.multistep))
            frames += batch.numel()
        elapsed = time.perf_counter() - started
        self.env_steps, self.episodes, self.successes = self.env_steps + frames, self.episodes + ended, self.successes + solved
        self.collect_s += elapsed
        trainer.row.update(env_steps=self.env_steps, env_steps_per_s=frames / elapsed, collect_s=self.collect_s)
        if ended:
            trainer.row["train_success"] = solved / ended
        self.curve.append({"step": trainer.step, "env_steps": self.env_steps, "episodes": ended, "successes": solved})

    def shutdown(self) -> None:
        if self.collector is not None:
            self.collector.shutdown()
            self.collector, self._iterator = None, None

    def state(self) -> dict:
        return {"env_steps": self.env_steps, "episodes": self.episodes, "successes": self.successes, "collect_s": self.collect_s,
                "curve": self.curve}

    def load_state(self, state: dict) -> None:
        self.env_steps, self.episodes, self.successes = state["env_steps"], state["episodes"], state["successes"]
        self.collect_s, self.curve = state["collect_s"], state["curve"]

    # -- as a callback: its state and the buffer travel with the checkpoint -------------------------

    def extras(self):
        def save(staging: Path) -> None:
            self.replay.dumps(staging / BUFFER_DIR)
            (staging / STATE_FILE).write_text(json.dumps(self.state()))

        return [save]

    def on_resume(self, trainer: Trainer) -> None:
        last = trainer.last_checkpoint
        self.replay.loads(last / BUFFER_DIR)
        self.load_state(json.loads((last / STATE_FILE).read_text()))
        print(f"[crl.finetune] resumed with {len(self.replay.online)} online and {len(self.replay.demos)} demo rows at "
              f"{self.env_steps} env steps", flush=True)


class ResidualEvaluation(Callback):
    """Every ``every`` updates (and at the last): ``evaluate(agent, episodes) -> result`` on held-out seeds;
    the success and subgoals go to the next log row and to :attr:`curve`."""

    def __init__(self, evaluate, every: int, episodes: int, collection: ResidualCollection | None = None):
        self.evaluate, self.every, self.episodes, self.collection = evaluate, every, episodes, collection
        self.curve: list[dict] = []
        self.eval_s = 0.0
        self.started = time.perf_counter()  # each point's wall_s counts from here (this process: a resume starts again)

    def after_update(self, trainer: Trainer) -> None:
        if self.episodes and (trainer.step % self.every == 0 or trainer.step == trainer.cfg.steps):
            self.evaluate_now(trainer)

    def evaluate_now(self, trainer: Trainer) -> None:
        """One evaluation now (at step 0: the frozen policy's own figure on the validation seeds, where the curve starts)."""
        started = time.perf_counter()
        result = self.evaluate(trainer.policy.model, self.episodes)
        self.eval_s += time.perf_counter() - started
        point = {"step": trainer.step, "env_steps": self.collection.env_steps if self.collection else None,
                 "wall_s": started - self.started, "success_rate": result["success_rate"], "subgoal_rates": result["subgoal_rates"]}
        self.curve.append(point)
        trainer.row["val_success"] = result["success_rate"]
        tqdm.write(f"[crl.finetune] step {trainer.step}, {point['env_steps']} env steps: success {result['success_rate']:.2f} "
                   f"{result['subgoal_rates']}")
        trainer.restart_clock()

    def extras(self):
        def save(staging: Path) -> None:
            (staging / VALIDATION_FILE).write_text(json.dumps({"curve": self.curve, "eval_s": self.eval_s}))

        return [save]

    def on_resume(self, trainer: Trainer) -> None:
        saved = json.loads((trainer.last_checkpoint / VALIDATION_FILE).read_text())
        self.curve, self.eval_s = saved["curve"], saved["eval_s"]


def evaluate_residual(agent: ResidualAgent, env, *, seeds, progress: bool = True) -> dict:
    """Episodes of the deterministic residual actor on ``env`` (a residual env of this process, terminating
    at success: success once per episode), one per seed: ``success_rate``, ``subgoal_rates``, lengths."""
    from crl.evaluation import Outcomes

    outcomes = Outcomes()
    policy = ResidualPolicy(agent).eval()
    with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
        for seed in tqdm(seeds, desc="evaluating the residual", disable=not progress, leave=False):
            env.set_seed(seed)
            outcomes.add(env.rollout(env.base_env.task.max_episode_steps, policy, break_when_any_done=True), env)
    return outcomes.summary(seeds)


def make_collector(factory, actor, cfg: FinetuneConfig, seed: int):
    """TorchRL's ``Collector`` (one simulator) or ``MultiSyncCollector`` (``cfg.collectors`` spawned
    processes, the actor's weights shared with them) over the residual env, endless."""
    if cfg.collectors == 1:
        env = factory()
        env.set_seed(seed)
        return Collector(env, actor, frames_per_batch=cfg.frames_per_batch, total_frames=-1)
    torch.multiprocessing.set_sharing_strategy("file_system")  # as crl.correction's collectors (see there)
    collector = MultiSyncCollector([factory] * cfg.collectors, actor, frames_per_batch=cfg.frames_per_batch, total_frames=-1,
                                   cat_results="stack", num_threads=torch.get_num_threads(), num_sub_threads=1, use_buffers=False,
                                   weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
    collector.set_seed(seed)
    return collector


def residual_trainer(agent: ResidualAgent, cfg: FinetuneConfig, *, factory, run_dir, task: str, evaluate=None, logger=None,
                     demo_factory=None, demo_cache: Path | None = None,
                     identity: dict | None = None) -> tuple[Trainer, ResidualCollection, ResidualEvaluation]:
    """The loop that fine-tunes ``agent`` on the residual env ``factory()`` builds (see the module
    docstring). ``evaluate(agent, episodes) -> result`` runs the in-training evaluations;
    ``demo_factory``: the same env with the expert's labels, for ``cfg.demo_episodes`` (their rows kept in
    ``demo_cache`` where given: :func:`collect_demos`); ``identity``: what a
    resume must match besides the task (the run's init, reward, returns)."""
    replay = ResidualReplay(cfg.capacity, cfg.batch_size, demo_share=cfg.demo_share, seed=cfg.seed)
    multistep = MultiStep(gamma=cfg.gamma, n_steps=cfg.n_step) if cfg.n_step > 1 else None
    policy = ResidualPolicy(agent)
    collection = ResidualCollection(partial(make_collector, factory, agent.actor, cfg), replay, cfg, multistep)
    loss = ResidualLoss(agent.loss, actor_params=agent.actor.module[0], bc_weight=cfg.bc_weight, q_weight=cfg.q_weight)
    evaluation = ResidualEvaluation(evaluate, cfg.eval_every, cfg.eval_episodes if evaluate is not None else 0, collection)
    callbacks = [TargetUpdate(loss, cfg.tau, cfg.critic_warmup), collection, evaluation, Checkpoints(cfg.checkpoint_every)]
    trainer = Trainer(policy, cfg.train_config(), sampler=replay, losses=[loss], collect=collection, callbacks=callbacks,
                      run_dir=run_dir, identity={"task": task, **(identity or {})}, seed=cfg.seed, logger=logger, desc="fine-tuning")
    if cfg.demo_episodes and demo_factory is not None:
        trainer.demo_source = lambda: collect_demos(demo_factory, replay, cfg, multistep, cache=demo_cache)
    return trainer, collection, evaluation


def collect_demos(factory, replay: ResidualReplay, cfg: FinetuneConfig, multistep: MultiStep | None, cache: Path | None = None) -> dict:
    """``cfg.demo_episodes`` episodes of :class:`ExpertResidual` through the residual env into
    ``replay.demos`` (one simulator, seeds from :data:`DEMO_SEED_BASE`, disjoint from the final evaluation's
    1,000,000 up and the validation's 2,000,000 up); returns their success rate.

    ``cache``: a directory named by everything the rows depend on (:func:`crl.finetune.job.demo_cache_dir`): its
    rows are loaded where it exists (the summary's ``"cached"`` is then its path, else ``None``), and written there,
    atomically, where not."""
    from tensordict import TensorDict

    from crl.io import staged_directory

    started = time.perf_counter()
    cache = Path(cache) if cache is not None else None
    if cache is not None and cache.is_dir():
        if not (cache / "rows").is_dir() or not (cache / "summary.json").is_file():
            raise FileNotFoundError(f"{cache} is a demo cache without rows/ and summary.json (written atomically, so not by crl): "
                                    "remove it to collect the expert's episodes again")
        replay.demos.extend(TensorDict.load_memmap(cache / "rows").clone())
        summary = json.loads((cache / "summary.json").read_text())
        return {**summary, "rows": len(replay.demos), "cached": str(cache), "collect_wall_s": summary["wall_s"],
                "wall_s": time.perf_counter() - started}
    summary = {**_expert_episodes(factory, replay, cfg, multistep, started), "cached": None}
    if cache is not None:
        with staged_directory(cache) as staging:
            replay.demos.storage[: len(replay.demos)].memmap(staging / "rows")
            (staging / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _expert_episodes(factory, replay: ResidualReplay, cfg: FinetuneConfig, multistep: MultiStep | None, started: float) -> dict:
    env = factory()
    spec = env.base_env.full_action_spec[keys.ACTION_KEY]
    actor = ExpertResidual(cfg.alpha, spec.space.low, spec.space.high)
    solved = 0
    try:
        with torch.no_grad():
            for i in tqdm(range(cfg.demo_episodes), desc="expert episodes through the residual"):
                env.set_seed(DEMO_SEED_BASE + 100_000 * cfg.seed + i)
                episode = env.rollout(env.base_env.task.max_episode_steps, actor, break_when_any_done=True)
                solved += bool(episode["next", keys.SUCCESS_KEY].any())
                replay.demos.extend(transitions(episode, multistep))
    finally:
        env.close()
    return {"episodes": cfg.demo_episodes, "success_rate": solved / max(cfg.demo_episodes, 1), "rows": len(replay.demos),
            "wall_s": time.perf_counter() - started}
