"""The one training loop of every phase: sample rows, sum the losses, update, fire the callbacks.

What a phase is made of is handed in, not owned:

- ``sampler``: anything with ``sample()`` returning a batch of rows (a TorchRL ``ReplayBuffer``, or
  :class:`~crl.correction.DemoAndCorrectionReplay` over the demos and a growing buffer);
- ``prepare``: ``prepare(batch, trainer) -> batch``, what turns sampled rows into the loss's input
  (instruction ids to text, augmentation, random shift: :class:`crl.training.bc.DemoRows`);
- ``losses``: TorchRL loss modules (or one factory ``policy -> loss``, for losses that must be built
  after the policy is sharded); the update minimises the sum of every ``loss_*`` entry of every loss,
  and each entry is logged under its own name;
- ``collect``: an optional :class:`Collection`, called before the update of every ``collect.every``-th
  step: a TorchRL collector and what turns its batch into rows of the sampler (DAgger's round);
- ``callbacks``: :class:`Callback` objects fired in order after each update: evaluation, checkpoints,
  curricula, diagnostics (which read the gradients between backward and the optimizer step).

The update itself is an :class:`~crl.training.updater.Updater`; checkpoints go through a
:class:`~crl.checkpoint.Checkpointer`, which saves every component by name in one atomic ``last/``.

Under ``torchrun`` each loss runs under ``DistributedDataParallel`` (or the policy is sharded with
``fully_shard``, ``cfg.strategy="fsdp"``), each rank trains on its slice of the global batch, and only
rank 0 logs, evaluates and writes checkpoints (every rank joins a sharded policy's checkpoint or
evaluation: the full weights are gathered to rank 0).
"""

from __future__ import annotations

import math
import random
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from crl.checkpoint import LAST, Checkpointer
from crl.distributed import Distributed, autocast, full_state_dicts, fully_shard_policy
from crl.modules.policy import CompressorVLAPolicy
from crl.training.config import TrainConfig
from crl.training.updater import Updater

__all__ = ["Trainer", "Callback", "Collection", "resume_fingerprint", "checkpoint_fingerprint"]


def _fingerprint(weights, optimizer_state: dict) -> str:
    """``"weights <sum>, moments <sum>"``: float64 sums of the floating-point ``weights`` and of the AdamW moments
    of ``optimizer_state`` (an ``optimizer.state_dict()``), each with ``math.fsum``: the same figure whatever the
    order of the tensors."""
    total = math.fsum(float(t.double().sum()) for t in weights if t.is_floating_point())
    moments = math.fsum(float(v.double().sum()) for state in optimizer_state["state"].values()
                        for k, v in state.items() if k in ("exp_avg", "exp_avg_sq"))
    return f"weights {total:.9e}, moments {moments:.9e}"


def resume_fingerprint(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> str:
    """The sums of every weight and buffer of ``model`` and of every AdamW moment of ``optimizer``, as a resume
    prints them, so a test (or a person) can check that what was loaded is what the checkpoint holds
    (:func:`checkpoint_fingerprint` reads the same from the files)."""
    return _fingerprint(model.state_dict().values(), optimizer.state_dict())


def checkpoint_fingerprint(last: Path) -> str:
    """:func:`resume_fingerprint` of a checkpoint directory (``last/``), from its files: one process, ddp, fsdp's
    full checkpoints and its sharded ones (DCP directories, read whole in this process)."""
    from safetensors.torch import load_file

    from crl.checkpoint import SHARDED_OPTIMIZER_DIR, TRAINER_STATE, load_trainer_state

    last = Path(last)
    state = load_trainer_state(last / TRAINER_STATE)
    if state.get("optimizer_format") == "sharded":
        from crl.modules.vla import SHARDED_WEIGHTS_DIR

        weights, optimizer_state = _read_dcp(last / "policy" / SHARDED_WEIGHTS_DIR), _read_dcp(last / SHARDED_OPTIMIZER_DIR)
        return _fingerprint(weights.values(), optimizer_state)
    # the iterate training resumes from: trainer.pt's where policy/ publishes a moving average
    weights = state["iterate"] if "iterate" in state else load_file(str(last / "policy" / "model.safetensors"))
    return _fingerprint(weights.values(), state["optimizer"])


def _read_dcp(directory: Path) -> dict:
    """A DCP checkpoint directory as one state dict in this process (no process group): torch's own conversion."""
    from torch.distributed.checkpoint.format_utils import dcp_to_torch_save

    with tempfile.TemporaryDirectory(prefix="crl-dcp-") as tmp:
        dcp_to_torch_save(str(directory), str(Path(tmp) / "state.pt"))
        return torch.load(Path(tmp) / "state.pt", weights_only=True)


class Callback:
    """What runs around the update; each hook a no-op unless overridden.

    - :meth:`after_backward`: the gradients exist, the weights are not yet updated (diagnostics);
    - :meth:`after_update`: after every update and the loop's log row (evaluation, checkpoints, curricula);
    - :meth:`on_resume`: after a checkpoint was loaded (a curriculum finds where it was);
    - :meth:`extras`: callables given each checkpoint's staging directory (state saved beside it).
    """

    def after_backward(self, trainer: Trainer, batch: TensorDictBase) -> None:
        pass

    def after_update(self, trainer: Trainer) -> None:
        pass

    def on_resume(self, trainer: Trainer) -> None:
        pass

    def extras(self) -> list[Callable[[Path], None]]:
        return []


class Collection:
    """A collection step: ``__call__(trainer)`` adds rows to the sampler, before the update of every
    ``every``-th step (step 0 included). DAgger's: the collector's batch, labelled, into its buffer."""

    every: int = 1

    def __call__(self, trainer: Trainer) -> None:
        raise NotImplementedError


class Trainer:
    """Train ``policy`` by the losses on the sampler's rows for ``cfg.steps`` updates; see :meth:`run`.

    Args:
        policy: the policy the run publishes (checkpoints and evaluations); the losses hold the
            parameters that train (all of the policy's but those of ``frozen``).
        cfg: optimisation and bookkeeping (:class:`~crl.training.config.TrainConfig`).
        sampler: where training rows come from (anything with ``sample()``).
        losses: TorchRL loss modules, or one callable ``policy -> loss`` built after sharding
            (``None``: :class:`~crl.objectives.ChunkBCLoss` on the whole policy).
        prepare: ``prepare(batch, trainer) -> batch`` on each sampled global batch, before the split
            over processes.
        collect: a :class:`Collection` (``None``: offline).
        callbacks: :class:`Callback` objects, fired in order.
        frozen: a part of the policy that does not train (no gradient, eval mode, out of the optimizer).
        run_dir: the checkpoints' directory.
        identity: what a resume must match (``{"task": ..., "tasks": ...}``), saved in ``trainer.pt``.
        seed: the loop's own generator (``trainer.generator``, for augmentation), saved and restored.
        device: where the policy, the batches and the losses live.
        dist: this process's place in a ``torchrun`` job.
        desc: the progress bar's label.

    Attributes:
        step, history: updates taken, logged rows (dicts with ``step``).
        row: entries callbacks add to the next log row (cleared when it is written).
        updater, checkpointer, generator, logger.

    Example:
        >>> trainer = Trainer(policy, TrainConfig(steps=100), sampler=buffer, run_dir="runs/x", identity={"task": "PickCube"})
        >>> trainer.maybe_resume(); trainer.run()
    """

    def __init__(self, policy: CompressorVLAPolicy, cfg: TrainConfig, *, sampler, run_dir, losses=None,
                 prepare: Callable[[TensorDictBase, Trainer], TensorDictBase] | None = None, collect: Collection | None = None,
                 callbacks: Sequence[Callback] = (), frozen: torch.nn.Module | None = None, identity: dict | None = None,
                 seed: int = 0, logger=None, device: torch.device | str = "cpu", dist: Distributed | None = None,
                 desc: str = "training"):
        self.policy, self.cfg, self.sampler, self.prepare, self.collect = policy, cfg, sampler, prepare, collect
        self.callbacks, self.identity, self.logger, self.desc = list(callbacks), dict(identity or {}), logger, desc
        self.device, self.dist = torch.device(device), dist or Distributed()
        self.dist.check_batch(cfg.batch_size)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.fsdp = self.dist.enabled and cfg.strategy == "fsdp"
        self.checkpointer = Checkpointer(self.run_dir, self.dist, fsdp=self.fsdp, sharded=cfg.checkpoint_format == "sharded")
        if not self.fsdp:  # fully_shard moves each rank's shards to its device instead: never the whole policy there
            policy.to(self.device)
        self.frozen = frozen
        if frozen is not None:
            frozen.requires_grad_(False)
        if self.fsdp:
            if losses is not None and (isinstance(losses, torch.nn.Module) or not callable(losses)):
                raise ValueError("train.strategy=fsdp shards the policy before its loss is built, and a loss given ready-made "
                                 "holds the unsharded parameters (replay=tokens' decoder loss is one): use train.strategy=ddp")
            blocks = fully_shard_policy(policy)
            if self.dist.is_main:
                print(f"[crl.train] fsdp: {blocks} transformer blocks and the policy's root sharded over {self.dist.world_size} "
                      "processes", flush=True)
        self.losses = [loss.to(self.device) for loss in self._build_losses(losses)]
        self.step_losses = self.losses  # what a step calls: the losses themselves, or their DDP wrappers
        if self.dist.enabled and not self.fsdp:
            from torch.nn.parallel import DistributedDataParallel

            # broadcasts rank 0's weights at construction; all-reduces (averages) gradients in backward
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.step_losses = [DistributedDataParallel(loss, device_ids=ids) for loss in self.losses]
        if self.fsdp and cfg.ema_decay:  # before the average copies the sharded policy
            raise ValueError("train.ema_decay needs the whole policy in each process; under train.strategy=fsdp set train.ema_decay=0")
        self.updater = Updater(policy.model, cfg)
        self.step = 0
        self.history: list[dict] = []
        self.row: dict = {}
        self.generator = torch.Generator().manual_seed(seed)
        self._window: dict[str, list[float]] = {}  # each loss entry of each step since the last log row
        self._grad_norms: list[float] = []  # each step's global norm before clipping, since the last log row

    def _build_losses(self, losses) -> list:
        if losses is None:
            from crl.objectives import ChunkBCLoss

            return [ChunkBCLoss(self.policy)]
        if isinstance(losses, torch.nn.Module):
            return [losses]
        if callable(losses):  # a factory: built on the (sharded) policy
            return [losses(self.policy)]
        return list(losses)

    # -- state --------------------------------------------------------------------------------------

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        return self.updater.optimizer

    @property
    def ema(self):
        return self.updater.ema

    @property
    def last_checkpoint(self) -> Path:
        return self.run_dir / LAST

    def state(self) -> dict:
        """What ``trainer.pt`` holds besides the optimizer (which the checkpointer adds)."""
        ema = self.updater.ema
        return {
            "step": self.step,
            **({"iterate": self.policy.model.state_dict(), "ema_updates": ema.n_averaged} if ema is not None else {}),
            "scheduler": self.updater.scheduler.state_dict(),
            "history": self.history,
            "config": asdict(self.cfg),
            **self.identity,
            "rng": {"torch": torch.get_rng_state(), "python": random.getstate(), "sampler": self.generator.get_state()},
        }

    def save_checkpoint(self) -> Path | None:
        """Write ``last/`` atomically (see :class:`~crl.checkpoint.Checkpointer`): the policy (its moving
        average where there is one), the loop's state, and every callback's extras. Under ``fsdp`` a
        collective (every rank calls it)."""
        ema = self.updater.ema
        extras = [extra for callback in self.callbacks for extra in callback.extras()]
        return self.checkpointer.save(self.policy.model, self.optimizer, self.state(),
                                      published=ema.module.state_dict() if ema is not None else None, extras=extras)

    def recover_checkpoint(self) -> None:
        self.checkpointer.recover()

    def maybe_resume(self) -> bool:
        """Load the last checkpoint of this run directory, if any. True when resumed."""
        self.checkpointer.recover()
        state = self.checkpointer.load(self.policy.model, self.optimizer, expect=self.identity, ema=self.updater.ema,
                                       ema_decay=self.cfg.ema_decay)
        if state is None:
            return False
        self.updater.scheduler.load_state_dict(state["scheduler"])
        self.step, self.history = state["step"], state["history"]
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        self.generator.set_state(state["rng"]["sampler"])
        for callback in self.callbacks:
            callback.on_resume(self)
        if self.fsdp:  # a shard's sums are not the run's: the full state, gathered to rank 0 (a collective)
            weights, optimizer_state = full_state_dicts(self.policy.model, self.optimizer)
            fingerprint = _fingerprint(weights.values(), optimizer_state) if self.dist.is_main else ""
        else:
            fingerprint = resume_fingerprint(self.policy.model, self.optimizer)
        if self.dist.is_main:
            print(f"[crl.train] resumed {self.last_checkpoint} at step {self.step} ({fingerprint})", flush=True)
        return True

    def evaluation_policy(self) -> CompressorVLAPolicy | None:
        """The policy evaluation runs: this one, its moving average (``cfg.ema_decay``), or under
        ``fsdp`` an unsharded copy on rank 0 (a collective: the full weights are gathered, written
        and read back; ``None`` elsewhere)."""
        if self.updater.ema is not None:  # the moving average of the weights, on the trainer's device
            return CompressorVLAPolicy(self.updater.ema.module).eval()
        if not self.fsdp:
            return self.policy
        weights, _ = full_state_dicts(self.policy.model)  # the weights only: the moments stay sharded
        if not self.dist.is_main:
            return None
        with tempfile.TemporaryDirectory(prefix=".eval-", dir=self.run_dir) as tmp:
            self.policy.model.save_pretrained(Path(tmp) / "policy", state_dict=weights)
            copy = CompressorVLAPolicy.from_pretrained(Path(tmp) / "policy")
        return copy.to(self.device)

    def log(self, row: dict) -> None:
        self.history.append(row)
        if self.logger is not None:
            for name, value in row.items():
                if name != "step" and isinstance(value, (int, float)):
                    self.logger.log_scalar(name, value, step=row["step"])

    # -- the loop -----------------------------------------------------------------------------------

    def train_mode(self) -> None:
        self.policy.train()
        if self.frozen is not None:
            self.frozen.eval()

    def train_step(self) -> dict[str, float]:
        """One update on one global batch; returns each ``loss_*`` entry (averaged over ranks)."""
        batch = self.sampler.sample()
        if self.prepare is not None:
            batch = self.prepare(batch, self)
        batch = self.dist.shard(batch).to(self.device, non_blocking=True)
        with autocast(self.device, self.cfg.precision):
            entries = {}
            for loss in self.step_losses:
                entries.update((name, value) for name, value in loss(batch).items() if name.startswith("loss_"))
            total = sum(entries.values())
        norm = self.updater.backward(total)
        self._grad_norms.append(float(norm.full_tensor() if hasattr(norm, "full_tensor") else norm))  # fsdp: a DTensor
        for callback in self.callbacks:
            callback.after_backward(self, batch)
        self.updater.apply()
        self.step += 1
        return {name: self.dist.mean(value.item()) for name, value in entries.items()}

    def restart_clock(self) -> None:
        """Start the log row's ``steps_per_s`` clock again: what ran since (an evaluation, a collection)
        is not the updates' time."""
        self._tick = time.perf_counter()

    @property
    def logs_now(self) -> bool:
        """Whether the update just taken writes a log row (``cfg.log_every``)."""
        return self.step % self.cfg.log_every == 0

    def run(self, *, until: int | None = None) -> dict:
        """Train to ``cfg.steps`` (or ``until``), from the step reached; returns a summary."""
        until = self.cfg.steps if until is None else until
        self.train_mode()
        start_step = self.step
        self.restart_clock()
        main = self.dist.is_main  # the other ranks train only: no logs, evaluations or checkpoints
        with tqdm(total=until, initial=self.step, desc=self.desc, disable=not main) as bar:
            while self.step < until:
                if self.collect is not None and self.step % self.collect.every == 0:
                    self.collect(self)
                    self.train_mode()
                    self._window = {}
                    self.restart_clock()
                for name, value in self.train_step().items():
                    self._window.setdefault(name, []).append(value)
                bar.update(1)
                if main and self.logs_now:
                    elapsed = time.perf_counter() - self._tick
                    first = next(iter(self._window.values()))
                    row = {"step": self.step, **{name: sum(v) / len(v) for name, v in self._window.items()},
                           "lr": self.updater.lr, "steps_per_s": len(first) / elapsed,
                           "grad_norm": sum(self._grad_norms) / len(self._grad_norms), **self.row}
                    self.log(row)
                    self._grad_norms, self.row = [], {}
                    losses = {name: v for name, v in row.items() if name.startswith("loss_")}
                    shown = {"loss": f"{sum(losses.values()):.4f}"} if len(losses) == 1 else \
                        {name.removeprefix("loss_"): f"{v:.4f}" for name, v in losses.items()}
                    bar.set_postfix(shown | ({"instr": f"{row['instruction_effect']:.3f}"} if "instruction_effect" in row else {}))
                    self._window = {}
                    self.restart_clock()
                for callback in self.callbacks:
                    callback.after_update(self)
        return {"start_step": start_step, "steps": self.step, "history": self.history}
