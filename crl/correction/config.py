"""The correction phase's settings (``correct.*``) and the choices they name."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

from crl.envs import get_task
from crl.training import TrainConfig


REPLAY_MODES = ("images", "tokens")
LABELS = ("expert", "self")  # the targets of collected rows: the expert's chunk (DAgger), or the policy's own (self-imitation)
COLLECTOR_BACKENDS = ("local", "distributed")
LAUNCHERS = ("mp", "submitit")
WORKER_SEED_STRIDE = 100_000  # a distributed collector's worker i collects from seeds seed + i x this
DISTRIBUTED_UNDER_TORCHRUN = (
    "correct.collector=distributed: TorchRL's DistributedCollector makes its own torch.distributed group (this process and its "
    "collector workers), which cannot coexist with torchrun's training group in the same process; run correct.py as one "
    "process (the workers collect elsewhere), or correct.collector=local under torchrun (each rank collects its own share)")
DISTRIBUTED_ONE_INSTRUCTION = (
    "correct.collector=distributed sends the workers' rows as tensors, without their instruction (the buffer takes the "
    "task's one instruction); {task} is collected under the phrasings {instructions}: use correct.collector=local")
FSDP_REFUSED = ("train.strategy=fsdp: the correction rounds evaluate and checkpoint on rank 0 alone, which a sharded policy "
                "cannot do; run them with train.strategy=ddp (the BC stage can be sharded: scripts/bc.py, then init=)")


@dataclass
class CorrectionConfig:
    """``correct.*`` in ``configs/correct.yaml``."""

    rounds: int = 4
    frames_per_round: int = 1000  # env steps collected (and labelled) per round; 0: none (the demos alone: the control)
    steps_per_round: int = 1000  # training steps after each collection
    beta: float = 0.5  # probability that the expert acts in round 0 ...
    beta_decay: float = 0.5  # ... times this per round: beta_r = beta * beta_decay**r
    capacity: int = 100_000  # correction rows kept (oldest evicted first); the demos are always kept
    eval_episodes: int = 20
    lr: float = 1e-4  # constant after the warm-up: a fifth of BC's peak (5e-4), twice its final rate
    warmup_steps: int = 0  # linear from 10% of lr over the first steps of round 1 (the optimizer starts fresh)
    seed: int = 0
    collectors: int = 1  # simulator processes collecting each round (TorchRL's MultiSyncCollector when > 1)
    collector: str = "local"  # local: in this job (Collector, MultiSyncCollector); distributed: TorchRL's DistributedCollector
    launcher: str = "mp"  # the distributed collector's workers: mp (processes on this machine) or submitit (SLURM jobs)
    slurm: dict = field(default_factory=dict)  # launcher=submitit: the executor's parameters, over TorchRL's DEFAULT_SLURM_CONF
    ema_decay: float = 0.0  # > 0: rounds evaluate and publish a moving average of the weights (collection runs the iterate)
    # None: every batch uniform over demo and correction rows (the corrections' share grows with the buffer);
    # a number in [0, 1]: that share of every batch from the corrections once there are any (RLPD's 0.5, fixed)
    correction_share: float | None = None
    labels: str = "expert"  # expert: the expert's chunk at every collected state; self: the policy's own executed chunks,
    # from its successful episodes alone (filtered self-imitation: beta must be 0)

    def __post_init__(self):
        for name in ("rounds", "steps_per_round", "capacity", "collectors"):
            if getattr(self, name) < 1:
                raise ValueError(f"correct.{name}={getattr(self, name)} must be >= 1")
        if self.frames_per_round < 0:
            raise ValueError(f"correct.frames_per_round={self.frames_per_round} must be >= 0 (0: train on the demos alone)")
        if self.eval_episodes < 0:
            raise ValueError(f"correct.eval_episodes={self.eval_episodes} must be >= 0")
        if not 0.0 <= self.beta <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError(f"correct.beta={self.beta} and correct.beta_decay={self.beta_decay} must be in [0, 1]")
        if self.lr <= 0:
            raise ValueError(f"correct.lr={self.lr} must be positive")
        if not 0 <= self.warmup_steps <= self.rounds * self.steps_per_round:
            raise ValueError(f"correct.warmup_steps={self.warmup_steps} must be in [0, rounds x steps_per_round = "
                             f"{self.rounds * self.steps_per_round}]")
        if self.collector not in COLLECTOR_BACKENDS:
            raise ValueError(f"correct.collector={self.collector!r}; expected one of {list(COLLECTOR_BACKENDS)}")
        if self.launcher not in LAUNCHERS:
            raise ValueError(f"correct.launcher={self.launcher!r}; expected one of {list(LAUNCHERS)}")
        if self.collector == "distributed" and self.launcher == "submitit":
            try:
                import submitit  # noqa: F401
            except ModuleNotFoundError as err:
                raise ModuleNotFoundError("correct.launcher=submitit submits the collector workers as SLURM jobs through "
                                          "submitit: pip install submitit (or correct.launcher=mp: processes on this machine)") from err
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"correct.ema_decay={self.ema_decay} must be in [0, 1) (e.g. 0.999; 0 turns the average off)")
        if self.frames_per_round % self.collectors:
            raise ValueError(f"correct.frames_per_round={self.frames_per_round} must be divisible by correct.collectors={self.collectors}")
        if self.labels not in LABELS:
            raise ValueError(f"correct.labels={self.labels!r}; expected one of {list(LABELS)}")
        if self.labels == "self" and self.beta != 0:
            raise ValueError(f"correct.labels=self is the policy imitating its own successes: the expert never acts, so "
                             f"correct.beta must be 0 (got {self.beta})")
        if self.correction_share is not None and not 0.0 <= self.correction_share <= 1.0:
            raise ValueError(f"correct.correction_share={self.correction_share} must be in [0, 1] (the share of every batch drawn "
                             "from the corrections), or null (uniform over all rows)")

    @classmethod
    def from_config(cls, cfg) -> CorrectionConfig:
        """``correct.*`` of a composed ``configs/correct.yaml``, interpolations resolved (``correct.ema_decay``
        is ``train.ema_decay``'s unless given), with ``buffer.capacity`` and ``seed``."""
        from omegaconf import OmegaConf

        return cls(**OmegaConf.to_container(cfg.correct, resolve=True), capacity=cfg.buffer.capacity, seed=cfg.seed)

    def check_processes(self, world_size: int, strategy: str, tasks: Sequence[str] = ()) -> None:
        """Refuse what a job of ``world_size`` torchrun processes collecting ``tasks`` (a suite's, or one)
        cannot run: fsdp (see :data:`FSDP_REFUSED`), a round that does not split evenly over every
        process's collectors (one set of ``collectors`` per task), or the distributed collector for rows
        whose instruction varies (several tasks, or a task's several phrasings: it ships tensors only)."""
        if world_size > 1 and strategy == "fsdp":
            raise ValueError(FSDP_REFUSED)
        if world_size > 1 and self.collector == "distributed":
            raise ValueError(DISTRIBUTED_UNDER_TORCHRUN)
        if self.frames_per_round and self.collector == "distributed":
            if len(tasks) > 1:
                raise ValueError(f"correct.collector=distributed collects one task, not {list(tasks)}: use correct.collector=local "
                                 "(one collector per task)")
            for name in tasks:
                if len(get_task(name).instructions) > 1:  # the phrasings its demos carry and its episodes take in turn
                    raise ValueError(DISTRIBUTED_ONE_INSTRUCTION.format(task=name, instructions=list(get_task(name).instructions)))
        shares = self.collectors * world_size
        if self.frames_per_round % shares:
            raise ValueError(f"correct.frames_per_round={self.frames_per_round} must be divisible by correct.collectors={self.collectors} "
                             f"x {world_size} processes = {shares}")
        if self.frames_per_round and self.frames_per_round < shares * len(tasks):
            raise ValueError(f"correct.frames_per_round={self.frames_per_round} gives some of the {len(tasks)} tasks no frames: "
                             f"expected at least {shares * len(tasks)} (correct.collectors={self.collectors} x {world_size} "
                             f"processes x {len(tasks)} tasks), or 0")

    def task_shares(self, world_size: int, tasks: int) -> list[int]:
        """Each task's frames of a round on one process: ``frames_per_round`` split over the processes,
        then as evenly as the collectors allow over the tasks (the first tasks take one more collector
        batch where it does not divide: 1,000 frames over 6 tasks are 167 x 4 + 166 x 2)."""
        units, rest = divmod(self.frames_per_round // world_size // self.collectors, tasks)
        return [self.collectors * (units + (i < rest)) for i in range(tasks)]

    def beta_at(self, round_: int) -> float:
        return self.beta * self.beta_decay**round_


def correction_train_config(train_cfg: TrainConfig, cfg: CorrectionConfig) -> TrainConfig:
    """The correction phase's optimisation: ``train_cfg`` (batch, weight decay, clipping, augmentation,
    precision) with the rounds' length and their own schedule, ``cfg.lr`` after ``cfg.warmup_steps``
    and constant, and the rounds' moving average."""
    return replace(train_cfg, steps=cfg.rounds * cfg.steps_per_round, lr=cfg.lr, warmup_steps=cfg.warmup_steps, decay_at=1.0,
                   ema_decay=cfg.ema_decay)
