"""Closed-loop correction (DAgger): the policy acts, the expert labels the states it reaches, the policy
trains on demos plus those labels.

One round:

1. a TorchRL ``Collector`` runs the current policy in the task's env, beta-mixed with the expert
   (:class:`~crl.experts.ExpertMixer`: with probability beta a chunk is the expert's), and the
   env's :class:`~crl.experts.ExpertLabels` transform writes the expert's chunk for every visited
   state, whoever acted;
2. those states, with the expert's chunks as targets, join a replay buffer beside the demos
   (:class:`DemoAndCorrectionReplay`: uniform over both; the corrections evict their oldest rows
   at capacity, the demos stay);
3. the policy trains ``steps_per_round`` steps (the training loop, :class:`~crl.training.Trainer`, with
   behaviour cloning's loss and checkpoints), then is evaluated on held-out seeds. With ``ema_decay > 0``
   the trainer also keeps a moving average of the weights: the rounds evaluate and publish the
   average, while the iterate trains and collects the next round.

With ``labels="self"`` (``correct.labels=self``) the same rounds are *filtered self-imitation*, the control that
asks whether the expert's labels are what helps: the policy acts alone (beta 0), the env has no expert,
and only the episodes that ended in success within a round's batch become rows, each step's target the
chunk of actions the policy executed from there (:func:`self_imitation_rows`).

Every round ends in one atomic checkpoint (policy, optimizer, scheduler, RNG, the correction
buffer and the round reached), so an interrupted run resumes at the last completed round with
every row collected in completed rounds (a round cut short is collected and trained again).

Under ``torchrun`` every rank collects its share of a round (``frames_per_round / world_size``
steps, in its own simulators, from its own seeds); the shares are gathered in rank order so that
every rank extends an identical buffer, then the ranks train data-parallel as in behaviour cloning
(each on its slice of the same global batch). Rank 0 alone evaluates, logs and checkpoints; a
restarted job resumes every rank from rank 0's checkpoint and buffer.

What the buffer holds (``replay``):

- ``"images"``: frames, state and targets; the whole policy trains (with random-shift augmentation).
- ``"tokens"``: the encoder (vision tower, compressor, projector, instruction embeddings) is frozen
  and each row holds its compressed visual tokens (``("vla_observation", "visual_tokens")``) instead
  of frames, in a TorchRL ``LazyMemmapStorage`` on disk under the run directory; the decoder (LLM,
  proprio projector, action queries and head) trains from them without running the vision tower.

The loss is the trainer's (``ChunkBCLoss``, on the decoder alone for tokens), the collector and the
buffer are TorchRL's: a later phase can swap the loss (e.g. ``ClipPPOLoss`` over a stochastic head
on the decoder) without touching them.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Sequence

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, ReplayBuffer, TensorStorage
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.weight_update import SharedMemWeightSyncScheme
from tqdm import tqdm

from crl import keys
from crl.data.dataset import DemoDataset, instruction_ids
from crl.distributed import Distributed
from crl.envs import ManiSkillEnv, get_task
from crl.envs.tasks import get_suite
from crl.evaluation import format_rates, policy_env_kwargs
from crl.experts import ExpertLabels, ExpertMixer
from crl.io import save_figure
from crl.modules.policy import instruction_list, make_closed_loop_actor
from crl.objectives import ChunkBCLoss
from crl.training import Callback, Collection, DemoRows, Diagnostics, TrainConfig, Trainer

__all__ = ["CorrectionConfig", "DemoAndCorrectionReplay", "correction_rows", "self_imitation_rows", "row_instructions", "collection_phrasings", "encode_rows", "make_correction_env",
           "correction_env_factory", "make_correction_collector", "DAgger",
           "REPLAY_MODES"]

ROUND_FILE, BUFFER_DIR, TOKEN_DIR = "correction.json", "corrections", "token_buffer"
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


class DemoAndCorrectionReplay:
    """Samples over the demo rows and the correction rows: uniformly, as one buffer over both would, or
    a fixed share of every batch from the corrections; two TorchRL buffers underneath so that capacity
    evicts corrections only.

    Args:
        demos: the demo rows (a :class:`~crl.data.dataset.DemoDataset`'s ``data``).
        capacity: correction rows kept; older ones are overwritten first (TorchRL's round-robin writer).
        batch_size: rows per :meth:`sample`.
        correction_share: ``None``: each row of a batch is a correction with probability (correction
            rows / all rows), so corrections gain weight as rounds add them (a collected row is every
            env step, a demo row every ``data.frame_stride``-th); a number: each row is a correction
            with that probability whenever there are corrections (RLPD samples half and half).
    """

    def __init__(self, demos: TensorDictBase, capacity: int, batch_size: int, *, seed: int = 0, storage=None,
                 correction_share: float | None = None):
        self.keys = [k for k in demos.keys(True, True) if k not in ("episode", "step")]
        self.demos = ReplayBuffer(storage=TensorStorage(demos.select(*self.keys)), sampler=RandomSampler())
        self.corrections = ReplayBuffer(storage=storage if storage is not None else LazyTensorStorage(capacity),
                                        sampler=RandomSampler())
        self.batch_size, self.correction_share = batch_size, correction_share
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.demos) + len(self.corrections)

    def extend(self, rows: TensorDictBase) -> None:
        missing = [k for k in self.keys if k not in rows.keys(True, True)]
        if missing:
            raise KeyError(f"correction rows lack {missing}; they need the demo rows' keys {self.keys}")
        self.corrections.extend(rows.select(*self.keys))

    def sample(self) -> TensorDictBase:
        n_corr = len(self.corrections)
        share = n_corr / len(self) if self.correction_share is None else self.correction_share
        from_corrections = int(torch.binomial(torch.tensor(float(self.batch_size)), torch.tensor(share),
                                              generator=self.generator)) if n_corr else 0
        parts = [self.demos.sample(self.batch_size - from_corrections)] if from_corrections < self.batch_size else []
        if from_corrections:
            parts.append(self.corrections.sample(from_corrections))
        return torch.cat(parts) if len(parts) > 1 else parts[0]

    def dumps(self, path: Path) -> None:
        if len(self.corrections):
            self.corrections.dumps(path)
        else:  # nothing collected yet (correct.frames_per_round=0): TorchRL cannot save an empty storage
            Path(path).mkdir(parents=True, exist_ok=True)

    def loads(self, path: Path) -> None:
        if any(Path(path).iterdir()):
            self.corrections.loads(path)


def correction_rows(batch: TensorDictBase, cameras, instructions: Sequence[str] | None = None) -> TensorDictBase:
    """Collected steps as training rows in the demo layout: the observation, and the expert's chunk
    for that observation as the target (``("vla_action", "chunk")``, ``action_is_pad``). With
    ``instructions`` (the dataset's list), each row also gets the id of the instruction it was
    collected under (``instruction_id``), as the demo rows carry it."""
    batch = batch.reshape(-1)
    rows = _observation_rows(batch, cameras, instructions)
    rows[keys.ACTION_CHUNK_KEY] = batch.get(keys.EXPERT_CHUNK_KEY)
    rows[keys.ACTION_IS_PAD_KEY] = batch.get(keys.EXPERT_IS_PAD_KEY)
    return rows


def self_imitation_rows(batch: TensorDictBase, cameras, chunk_size: int, instructions: Sequence[str] | None = None) -> TensorDictBase:
    """The steps of the episodes that ended in success within ``batch`` (a collector's ``[T]`` or ``[workers, T]``) as
    training rows in the demo layout, each step's target the chunk of actions the policy executed from there on
    (TorchRL's ``ActionChunkTransform`` over the episode's steps, padded past its end as demo rows are). Steps of
    episodes that failed, or that are still running at the batch's end, give no rows; an episode that began in the
    previous batch gives the steps this batch holds."""
    from torchrl.envs.transforms import ActionChunkTransform

    if batch.ndim == 1:
        batch = batch.unsqueeze(0)
    chunker = ActionChunkTransform(chunk_size)
    parts = []
    for worker in batch.unbind(0):  # one worker's steps in time order: each episode a contiguous run of traj_ids
        actions = worker.get(keys.ACTION_KEY)
        chunk = torch.zeros(*actions.shape[:1], chunk_size, *actions.shape[1:], dtype=actions.dtype)
        is_pad = torch.ones(actions.shape[0], chunk_size, dtype=torch.bool)
        keep = torch.zeros(actions.shape[0], dtype=torch.bool)
        trajectory = worker.get(("collector", "traj_ids")).reshape(-1)
        ended = (worker.get(("next", keys.DONE_KEY)) & worker.get(("next", keys.SUCCESS_KEY))).reshape(-1)
        for t in torch.unique(trajectory).tolist():
            steps = (trajectory == t).nonzero().squeeze(-1)
            if not ended[steps[-1]]:
                continue
            chunked = chunker(TensorDict({keys.ACTION_KEY: actions[steps]}, batch_size=[steps.numel()]))
            chunk[steps], is_pad[steps], keep[steps] = chunked[keys.ACTION_CHUNK_KEY], chunked[keys.ACTION_IS_PAD_KEY], True
        rows = _observation_rows(worker, cameras, instructions)
        rows[keys.ACTION_CHUNK_KEY], rows[keys.ACTION_IS_PAD_KEY] = chunk, is_pad
        parts.append(rows[keep])
    return torch.cat(parts)


def _observation_rows(batch: TensorDictBase, cameras, instructions: Sequence[str] | None) -> TensorDict:
    rows = {(*keys.IMAGE_KEY, c): batch.get((*keys.IMAGE_KEY, c)) for c in cameras}
    rows[keys.STATE_KEY] = batch.get(keys.STATE_KEY)
    if instructions is not None:
        rows[keys.INSTRUCTION_ID_KEY] = instruction_ids(row_instructions(batch), instructions)
    return TensorDict(rows, batch_size=batch.batch_size)


def row_instructions(rows: TensorDictBase) -> list[str]:
    """The instruction of each row of a flat TensorDict (one shared string or one per row)."""
    return instruction_list(rows[keys.INSTRUCTION_KEY], rows.shape[0])


def encode_rows(policy, rows: TensorDictBase, instructions: str | Sequence[str], *, batch_size: int = 256) -> TensorDictBase:
    """``rows`` with their frames replaced by the encoder's compressed visual tokens (no gradient,
    eval mode): what a token replay buffer stores. Every other entry is kept.

    ``instructions``: one instruction for every row, or the dataset's list, indexed by each row's
    ``instruction_id`` (the SRC / STC guidance differs per instruction, so the tokens do too)."""
    image_keys = [(*keys.IMAGE_KEY, c) for c in policy.config.cameras]
    encoder, was_training = policy.encoder, policy.encoder.training
    encoder.eval()
    parts = []
    try:
        with torch.no_grad():
            for start in range(0, rows.shape[0], batch_size):
                part = rows[start : start + batch_size].copy()
                if isinstance(instructions, str):
                    part.set_non_tensor(keys.INSTRUCTION_KEY, instructions)
                else:
                    ids = part.get(keys.INSTRUCTION_ID_KEY).tolist()
                    part.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list([instructions[i] for i in ids]))
                parts.append(encoder(part).exclude(*image_keys, keys.INSTRUCTION_KEY).cpu())  # buffers live on the CPU
    finally:
        encoder.train(was_training)
    return torch.cat(parts)


def collection_phrasings(task: str, instructions: Sequence[str]) -> tuple[str, ...] | None:
    """The phrasings a task's correction episodes take in turn: its training phrasings among
    ``instructions`` (the dataset's list, every phrasing of its tasks: demo ``i`` of a task carries
    phrasing ``i mod n``, so with as many demos as phrasings every one is trained on), so that each
    collected row has an instruction id the buffer knows; ``None`` (the env's own instruction) where
    the list has none of them, which :func:`correction_rows` then refuses, naming it."""
    phrasings = tuple(text for text in get_task(task).phrasings("train") if text in instructions)
    return phrasings or None


def row_bytes(rows: TensorDictBase) -> int:
    """Bytes one row of ``rows`` occupies in a buffer (every tensor entry)."""
    return sum(t[0].numel() * t.element_size() for t in rows.values(True, True))


def make_correction_env(task: str, policy, env_kwargs: dict | None = None, *, instructions: Sequence[str] | None = None) -> TransformedEnv:
    """The task's env as the policy sees it (cameras, views, proprio), with ``InitTracker`` and the
    expert's labels on every observation; ``instructions``: the phrasings its episodes take in turn
    (``None``: the task's instruction)."""
    return correction_env_factory(task, policy, env_kwargs, instructions=instructions)()


def correction_env_factory(task: str, policy, env_kwargs: dict | None = None, *, seed: int | None = None,
                           instructions: Sequence[str] | None = None, expert: bool = True) -> partial:
    """A picklable ``() -> env`` of :func:`make_correction_env`: what a collector worker process builds
    (seeded with ``seed`` when given, before its first reset); ``expert=False``: without the expert's labels
    (self-imitation's env: no labeller simulator)."""
    kwargs = dict(image_size=policy.config.vision.image_size, cameras=list(policy.config.cameras), **policy_env_kwargs(policy, env_kwargs))
    if instructions is not None:
        kwargs["instruction"] = list(instructions)
    return partial(_correction_env, task, policy.config.chunk_size if expert else 0, kwargs, seed)


def _correction_env(task: str, chunk_size: int, kwargs: dict, seed: int | None = None) -> TransformedEnv:
    """``chunk_size`` 0: no expert labels."""
    env = TransformedEnv(ManiSkillEnv(task, **kwargs), Compose(InitTracker(), *([ExpertLabels(chunk_size)] if chunk_size else [])))
    if seed is not None:
        env.set_seed(seed)
    return env


def make_correction_collector(task: str, policy, actor, env_kwargs: dict | None = None, *, frames_per_batch: int,
                              total_frames: int, collectors: int = 1, seed: int = 0, backend: str = "local",
                              launcher: str = "mp", slurm: dict | None = None, instructions: Sequence[str] | None = None,
                              expert: bool = True):
    """TorchRL's ``Collector`` over one correction env, or its ``MultiSyncCollector`` over
    ``collectors`` of them, one simulator (and labeller) per spawned process; with
    ``backend="distributed"``, TorchRL's ``DistributedCollector`` over ``collectors`` workers.

    All yield ``frames_per_batch`` steps per iteration with the same entries; the multi-process
    ones stack their workers' steps (``[collectors, frames_per_batch / collectors]``). The
    MultiSyncCollector's workers hold copies of ``actor`` whose weights (and the mixer's beta, a
    buffer) follow the main process's through ``update_policy_weights_()``. Several collectors
    switch torch's tensor sharing strategy to ``"file_system"`` for the process (see the comment below).

    The distributed collector (``sync=True``: each worker collects its share when the trainer asks
    for a batch; ``update_policy_weights_()`` sends the weights and beta before it) joins its
    workers in a ``torch.distributed`` group of its own (gloo; port ``TCP_PORT``, default 10003,
    and the next for its store): ``launcher="mp"`` starts them as processes on this machine,
    ``"submitit"`` as SLURM jobs on other nodes (``slurm``: the submitit executor's parameters,
    over TorchRL's defaults: partition ``train``, 32 CPUs, 10 minutes). Its rows travel as
    tensors: the instruction string is not sent, and every worker's env carries the task's one
    instruction, which the receiving buffer already holds (so it refuses several ``instructions``).
    It first runs one batch in this process to learn the layout (TorchRL builds its receive buffer
    so), then closes that env.

    ``instructions``: the phrasings the envs' episodes take in turn (``None``: the task's instruction);
    ``expert=False``: envs without the expert's labels (self-imitation).
    """
    if backend == "distributed" and instructions is not None and len(instructions) > 1:
        raise ValueError(DISTRIBUTED_ONE_INSTRUCTION.format(task=task, instructions=list(instructions)))
    if collectors == 1 and backend == "local":
        env = correction_env_factory(task, policy, env_kwargs, instructions=instructions, expert=expert)()
        env.set_seed(seed)
        return Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames)
    # Tensors (the actor) reach the spawned workers through shared memory. With torch's default
    # "file_descriptor" strategy a worker failed to rebuild one ("unable to resize file <filename not
    # specified> ...: Invalid argument") every time in benchmarks/collector_scaling.py and once in the
    # test suite, for MultiSyncCollector and DistributedCollector alike; "file_system" (shared files by
    # name, torch's other strategy) started them every time.
    torch.multiprocessing.set_sharing_strategy("file_system")
    if backend == "distributed":
        from torchrl.collectors.distributed import DistributedCollector

        # each worker's env seeded where it is built, before its collector's first reset, from its own block of seeds
        factories = [correction_env_factory(task, policy, env_kwargs, seed=seed + WORKER_SEED_STRIDE * i, instructions=instructions,
                                            expert=expert) for i in range(collectors)]
        return DistributedCollector(factories, actor, frames_per_batch=frames_per_batch, total_frames=total_frames, sync=True,
                                    launcher=launcher, backend="gloo", slurm_kwargs=slurm or None)
    # atomic=True (TorchRL 0.16's default, given now: 0.15 warns without it): each worker keeps its own copy of the
    # weights and takes the trainer's at update_policy_weights_(), which every round calls before collecting. The
    # batches are those of atomic=False (workers reading the trainer's parameters in place), since MultiSyncCollector's
    # workers wait while the trainer steps (they start a batch at next()); the explicit choice keeps it so after 0.16.
    # use_buffers=False: every batch travels whole. With TorchRL's shared buffers (the default for static specs) only
    # the tensors are refreshed after the first batch, and each row's instruction, a Python string, kept the first
    # batch's: wrong from the second batch on once episodes take several phrasings in turn
    collector = MultiSyncCollector([correction_env_factory(task, policy, env_kwargs, instructions=instructions, expert=expert)] * collectors,
                                   actor,
                                   frames_per_batch=frames_per_batch, total_frames=total_frames, cat_results="stack",
                                   num_threads=torch.get_num_threads(), num_sub_threads=1,  # keep the trainer's threads
                                   use_buffers=False, weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)})
    collector.set_seed(seed)
    return collector


class DAgger:
    """DAgger rounds on top of a behaviour-cloned ``policy``; see the module docstring.

    Args:
        policy: the policy to correct (its normalisation statistics are kept).
        dataset: the demos (they stay in the buffer).
        cfg: the rounds' settings.
        train_cfg: optimisation settings (batch, weight decay, clip, augmentation); its ``lr`` and
            schedule are replaced by ``cfg.lr``, constant.
        run_dir: checkpoints, the buffer, ``rounds.csv`` and ``correction_curve.png``.
        task: the run's task or suite (its checkpoints are refused by another's run).
        evaluate: ``evaluate(policy, episodes) -> dict`` (``success_rate``, ``subgoal_rates``): on held-out seeds.
        tasks: the tasks collected and labelled (``None``: ``task`` alone); a suite's: each round's frames
            are split evenly over them, one collector per task, every task's episodes taking in turn
            the training phrasings its demos carry, every collector from the same seed (the first scene
            of the run, or of the round it resumed at, shared by the tasks; later ones, in that round and
            the next, follow each env's own sequence: the collectors live for the whole run).
        replay: ``"images"`` or ``"tokens"`` (see the module docstring).
        augment: applied to every sampled batch, demo and correction rows alike (see
            :class:`~crl.training.DemoRows`); rows of tokens pass through it unchanged.
        dist: this process's place in a ``torchrun`` job (see the module docstring).

    Example:
        >>> dagger = DAgger(policy, dataset, CorrectionConfig(rounds=2), TrainConfig(), run_dir="runs/c",
        ...                 task="PickCube", evaluate=lambda p, n: evaluate(p, "PickCube", episodes=n))
        >>> history = dagger.run()
    """

    def __init__(self, policy, dataset: DemoDataset, cfg: CorrectionConfig, train_cfg: TrainConfig, *, run_dir, task: str,
                 evaluate, tasks: Sequence[str] | None = None, logger=None, env_kwargs: dict | None = None, replay: str = "images",
                 augment=None, device: torch.device | str = "cpu", dist: Distributed | None = None):
        if replay not in REPLAY_MODES:
            raise ValueError(f"replay={replay!r}; expected one of {list(REPLAY_MODES)}")
        self.dist = dist or Distributed()
        self.tasks = tuple(tasks) if tasks is not None else get_suite(task)  # a task: itself alone
        cfg.check_processes(self.dist.world_size, train_cfg.strategy, self.tasks)
        self.policy, self.cfg, self.task, self.evaluate_fn, self.mode = policy, cfg, task, evaluate, replay
        self.instructions = dataset.instructions
        self.run_dir = Path(run_dir)
        self.env_kwargs = env_kwargs or {}
        # an instruction given in env_kwargs is every episode's (correction_rows checks the demos carry it)
        self.phrasings = {name: None if "instruction" in self.env_kwargs else collection_phrasings(name, self.instructions)
                          for name in self.tasks}
        if replay == "tokens":  # the encoder is frozen (below): the tokens of a row never go stale
            demos = encode_rows(policy, dataset.data, dataset.instructions)
            scratch = self.run_dir / TOKEN_DIR / (f"rank{self.dist.rank}" if self.dist.enabled else "")
            # scratch space only (a checkpoint holds its own copy of the buffer, loaded on resume), but a
            # LazyMemmapStorage refuses to write over the files a previous run left in it: cleared first
            shutil.rmtree(scratch, ignore_errors=True)
            storage = LazyMemmapStorage(cfg.capacity, scratch_dir=scratch)  # each rank its own files
        else:
            demos, storage = dataset.data, None
        self.replay = DemoAndCorrectionReplay(demos, cfg.capacity, train_cfg.batch_size, seed=cfg.seed, storage=storage,
                                              correction_share=cfg.correction_share)
        self.bytes_per_row = row_bytes(demos.select(*self.replay.keys)[:1])
        tokens = replay == "tokens"
        self.round = 0
        self.rounds: list[dict] = []
        self.started = time.perf_counter()  # wall time counts across resumes: see maybe_resume
        self._collectors, self._iterators, self._mixer = [], [], None
        self._round_info: dict = {}
        # the normalisation statistics are the BC policy's; a curriculum is the BC stage's (the rounds
        # rewrite rows from their start, on their own replay's draws)
        self.trainer = Trainer(
            policy, correction_train_config(train_cfg, cfg), sampler=self.replay, run_dir=self.run_dir,
            losses=ChunkBCLoss(policy.decoder) if tokens else None, frozen=policy.encoder if tokens else None,
            prepare=DemoRows(dataset.instructions, policy.config.cameras, shift=train_cfg.random_shift, augment=augment),
            collect=_RoundCollection(self), callbacks=[Diagnostics(dataset.meta.get("state_columns")), _RoundEnd(self)],
            identity={"task": task, "tasks": list(tasks) if tasks is not None else None}, seed=cfg.seed, logger=logger,
            device=device, dist=self.dist, desc="correction")

    # -- checkpoints: the trainer's, plus the buffer and the round -------------------------------

    def _save_round(self, staging: Path) -> None:
        self.replay.dumps(staging / BUFFER_DIR)
        (staging / ROUND_FILE).write_text(json.dumps({"round": self.round, "replay": self.mode, "rounds": self.rounds}, indent=2))

    def maybe_resume(self) -> bool:
        last = self.trainer.last_checkpoint
        self.trainer.recover_checkpoint()  # before any rank reads it
        if not last.exists():
            return False
        if not (last / ROUND_FILE).is_file():
            raise FileNotFoundError(f"{last} is a checkpoint without {ROUND_FILE}: not a correction run's (use another checkpoint_dir)")
        state = json.loads((last / ROUND_FILE).read_text())
        if state.get("replay", "images") != self.mode:  # checked first: the optimizers of the two differ too
            raise ValueError(f"{last} holds a replay={state.get('replay', 'images')} buffer; this run asks for replay={self.mode} "
                             "(use another checkpoint_dir, or the same replay)")
        if not self.trainer.maybe_resume():
            return False
        self.round, self.rounds = state["round"], state["rounds"]
        self.replay.loads(last / BUFFER_DIR)
        if self.rounds:
            self.started -= self.rounds[-1]["wall_s"]
        print(f"[crl.correct] resumed after round {self.round} with {len(self.replay.corrections)} correction rows", flush=True)
        return True

    # -- the rounds --------------------------------------------------------------------------------

    def run(self) -> list[dict]:
        """The remaining rounds: the loop collects before each round's updates (:class:`_RoundCollection`)
        and evaluates and checkpoints after them (:class:`_RoundEnd`)."""
        if self.round == 0 and not self.rounds and self.cfg.eval_episodes:  # the starting point, for the curve
            self._record(-1, collected=0, expert_share=0.0, collect_s=0.0, train_s=0.0)
        if self.round >= self.cfg.rounds:
            return self.rounds
        rank, world = self.dist.rank, self.dist.world_size
        # this round's beta from the start: the workers of a multi-process collector get the actor as it is now
        if self.cfg.labels == "self":  # the policy alone, re-planning as it is evaluated
            actor = make_closed_loop_actor(self.policy, self.trainer.cfg.replan_interval)
        else:
            self._mixer = ExpertMixer(self.cfg.beta_at(self.round), seed=self.cfg.seed + self.round + 1000 * rank)
            actor = ExpertMixer.chunked_actor(self.policy, self._mixer, self.trainer.cfg.replan_interval)
        # correction seeds: from 0 up, far below the evaluation's; each rank starts its own sequence; a suite's
        # tasks the same one
        shares = self.cfg.task_shares(world, len(self.tasks))
        # frames_per_round=0: no collector, every round trains on the demos alone (the same steps, rate and
        # evaluations as a correction run: what continued training does without correction data)
        self._collectors = [make_correction_collector(name, self.policy, actor, self.env_kwargs, frames_per_batch=share,
                                                      total_frames=share * (self.cfg.rounds - self.round),
                                                      collectors=self.cfg.collectors, backend=self.cfg.collector,
                                                      launcher=self.cfg.launcher, slurm=self.cfg.slurm,
                                                      seed=self.cfg.seed + 1000 * self.round + rank, instructions=self.phrasings[name],
                                                      expert=self.cfg.labels == "expert")
                            for name, share in zip(self.tasks, shares)] if self.cfg.frames_per_round else []
        try:
            self._iterators = [iter(collector) for collector in self._collectors]
            self.trainer.run()
        finally:
            for collector in self._collectors:
                collector.shutdown()
            self._collectors, self._iterators = [], []
        return self.rounds

    def _collect(self) -> None:
        """A round's collection: every task's share through its collector, labelled, into the buffer."""
        if self._mixer is not None:
            self._mixer.beta = self.cfg.beta_at(self.round)
        self.policy.eval()
        start = time.perf_counter()
        collected, expert_share = 0, 0.0
        if self._collectors:
            if self.cfg.collectors > 1 or self.cfg.collector == "distributed":  # the workers' copies: this round's weights and beta
                for collector in self._collectors:
                    collector.update_policy_weights_()
            batches = [next(iterator) for iterator in self._iterators]  # each task's share, in turn
            if self.cfg.labels == "self":
                rows = torch.cat([self_imitation_rows(batch, self.policy.config.cameras, self.policy.config.chunk_size, self.instructions)
                                  for batch in batches])
            else:
                rows = torch.cat([correction_rows(batch, self.policy.config.cameras, self.instructions) for batch in batches])
            if self.mode == "tokens" and rows.shape[0]:
                rows = encode_rows(self.policy, rows, self.instructions)
            rows = self.dist.gather(rows)  # every rank's share, in rank order, on every rank
            if rows.shape[0]:  # self-imitation: a round without a success adds nothing
                self.replay.extend(rows)
            collected = rows.shape[0]
            if self.cfg.labels == "expert":
                acted = torch.cat([batch.get(keys.EXPERT_ACTED_KEY).reshape(-1).float() for batch in batches])
                expert_share = self.dist.mean(float(acted.mean()))
        self._round_info = dict(collected=collected, expert_share=expert_share, collect_s=time.perf_counter() - start,
                                train_start=time.perf_counter())
        self.round += 1

    def _end_round(self) -> None:
        """After a round's updates: evaluate and record it, then checkpoint (policy, optimizer, RNG, buffer, records)."""
        info = dict(self._round_info)
        train_s = time.perf_counter() - info.pop("train_start")
        self._record(self.round - 1, **info, train_s=train_s)
        if self.dist.is_main:
            self.trainer.save_checkpoint()

    def _record(self, round_: int, **info) -> None:
        start = time.perf_counter()
        evaluates = self.cfg.eval_episodes and self.dist.is_main  # the other ranks wait at the next collective
        result = self.evaluate_fn(self.trainer.evaluation_policy(), self.cfg.eval_episodes) if evaluates else None
        row = {"round": round_ + 1, "beta": self.cfg.beta_at(round_) if round_ >= 0 else None,
               "buffer_corrections": len(self.replay.corrections), "buffer_demos": len(self.replay.demos),
               "step": self.trainer.step, **info, "eval_s": time.perf_counter() - start,
               "wall_s": time.perf_counter() - self.started}
        if result is not None:
            row.update(success_rate=result["success_rate"], subgoal_rates=result["subgoal_rates"])
            if result.get("seeds"):  # crl.evaluation's results name them; a caller's own evaluate may not
                row["eval_seeds"] = [min(result["seeds"]), max(result["seeds"])]
        self.rounds.append(row)
        if self.trainer.logger is not None:
            for name in ("success_rate", "buffer_corrections", "expert_share", "collect_s", "train_s"):
                if isinstance(row.get(name), (int, float)):
                    self.trainer.logger.log_scalar(f"correct/{name}", row[name], step=row["round"])
        if not self.dist.is_main:
            return
        tqdm.write(f"[crl.correct] round {row['round']}: "
                   + (f"success {row['success_rate']:.0%} ({format_rates(row['subgoal_rates'])}), " if result else "")
                   + f"{row['buffer_corrections']} correction rows, expert acted {info['expert_share']:.0%}, "
                   f"collect {info['collect_s']:.0f} s, train {info['train_s']:.0f} s")


def correction_train_config(train_cfg: TrainConfig, cfg: CorrectionConfig) -> TrainConfig:
    """The correction phase's optimisation: ``train_cfg`` (batch, weight decay, clipping, augmentation,
    precision) with the rounds' length and their own schedule, ``cfg.lr`` after ``cfg.warmup_steps``
    and constant, and the rounds' moving average."""
    return replace(train_cfg, steps=cfg.rounds * cfg.steps_per_round, lr=cfg.lr, warmup_steps=cfg.warmup_steps, decay_at=1.0,
                   ema_decay=cfg.ema_decay)


class _RoundCollection(Collection):
    """The loop's collection step: before the first update of each round."""

    def __init__(self, dagger: DAgger):
        self.dagger, self.every = dagger, dagger.cfg.steps_per_round

    def __call__(self, trainer: Trainer) -> None:
        self.dagger._collect()


class _RoundEnd(Callback):
    """After the last update of each round: its record and checkpoint (the buffer and round saved beside)."""

    def __init__(self, dagger: DAgger):
        self.dagger = dagger

    def after_update(self, trainer: Trainer) -> None:
        if trainer.step % self.dagger.cfg.steps_per_round == 0:
            self.dagger._end_round()

    def extras(self):
        return [self.dagger._save_round]


def write_rounds_csv(rounds: list[dict], path: Path) -> None:
    """One row per round (subgoal rates as columns)."""
    from crl.training import write_history_csv

    flat = [{**{k: v for k, v in r.items() if k != "subgoal_rates"},
             **{f"eval_{k}": v for k, v in r.get("subgoal_rates", {}).items()}} for r in rounds]
    write_history_csv(flat, path)


def round_success_label(rounds: list[dict]) -> str:
    """The round curve's axis: the seed block every round evaluated (the validation seeds under
    ``scripts/correct.py``, not the final test block), where they all name the same one."""
    seeds = {tuple(r.get("eval_seeds", ())) for r in rounds}
    if len(seeds) == 1 and len(first_last := seeds.pop()) == 2:
        return f"episodes reaching it, seeds {first_last[0]}..{first_last[1]}"
    return "episodes reaching it, round evaluation"


def round_curves(evaluated: list[dict]) -> dict[str, list[float]]:
    """The curves of evaluated rounds: ``success`` and every subgoal rate that all of them report (e.g.
    PegInsertionSide's ``is_peg_grasped``: where success stays ~0 the subgoals are what moves)."""
    curves = {"success": [r["success_rate"] for r in evaluated]}
    rates = [r.get("subgoal_rates") or {} for r in evaluated]
    shared = [key for key in rates[0] if key != "success" and all(key in r for r in rates)] if rates else []
    return curves | {key: [r[key] for r in rates] for key in shared}


def plot_rounds(rounds: list[dict], path: Path) -> None:
    """Success (solid) and the subgoal rates (dashed) against round and against wall time, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    evals = [r for r in rounds if "success_rate" in r]
    fig, (by_round, by_time) = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    numbers, minutes = [r["round"] for r in evals], [r["wall_s"] / 60 for r in evals]
    for name, curve in round_curves(evals).items():
        style = dict(color="tab:green") if name == "success" else dict(linestyle="--", alpha=0.8)
        by_round.plot(numbers, curve, marker="o", label=name, **style)
        by_time.plot(minutes, curve, marker="o", label=name, **style)
    by_round.xaxis.set_major_locator(MaxNLocator(integer=True))  # rounds, not fractions of one
    by_round.set_xlabel("correction round (0: the starting policy)")
    by_round.set_ylabel(round_success_label(evals))
    by_round.set_ylim(-0.02, 1.02)
    by_round.legend(fontsize="small")
    by_time.set_xlabel("wall time of the correction phase (min)")
    fig.suptitle("DAgger")
    fig.tight_layout()
    save_figure(fig, path)
