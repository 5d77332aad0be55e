"""The envs and TorchRL collectors a correction round collects with: the task's env with the expert's labels
(and, for DAgger, its beta-mixer) around the policy's closed-loop actor."""

from __future__ import annotations

from functools import partial
from typing import Sequence

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.weight_update import SharedMemWeightSyncScheme

from crl.correction.config import DISTRIBUTED_ONE_INSTRUCTION, WORKER_SEED_STRIDE
from crl.envs import ManiSkillEnv
from crl.evaluation import policy_env_kwargs
from crl.experts import ExpertLabels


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
    return partial(_correction_env, task, kwargs, seed, expert_chunk=policy.config.chunk_size if expert else None)


def _correction_env(task: str, kwargs: dict, seed: int | None = None, *, expert_chunk: int | None) -> TransformedEnv:
    """``expert_chunk``: the length of the expert's labelled chunks; ``None``: no expert labels."""
    labels = [ExpertLabels(expert_chunk)] if expert_chunk is not None else []
    env = TransformedEnv(ManiSkillEnv(task, **kwargs), Compose(InitTracker(), *labels))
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
