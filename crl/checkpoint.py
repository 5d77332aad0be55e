"""A run directory's checkpoints: what a save writes, how it is published, and what a resume checks.

One checkpoint is one directory, ``<run_dir>/last/``, written whole in a staging directory and renamed
over the previous one (:func:`crl.io.replace_directory`), so an interrupted save leaves the previous
checkpoint readable. It holds:

- ``policy/``: the published policy (``save_pretrained``: loadable alone by ``from_pretrained``,
  ``rollout_eval.py`` and the benchmarks); the moving average where the run keeps one;
- ``trainer.pt``: the training state (step, history, optimizer, scheduler, RNG states, the config, the
  task, the named state of every other component), loaded with ``weights_only=True``;
- whatever a phase adds in the same atomic step (a correction buffer, the round reached).

Three optimizer formats, chosen by how the policy is held: ``indices`` (one process, or ddp),
``names`` (fsdp, the full state gathered to rank 0) and ``sharded`` (fsdp, each rank's DCP shards in
``optimizer.dcp/`` and ``policy/model.dcp/``). A resume refuses, before loading anything, a
checkpoint written by another policy, task, format, moving-average setting or parameter grouping.
"""

from __future__ import annotations

import pickle
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import torch

from crl.distributed import Distributed, full_state_dicts, load_full_state_dicts, load_sharded, save_sharded
from crl.io import recover_directory, replace_directory

__all__ = ["Checkpointer", "load_trainer_state", "LAST", "TRAINER_STATE", "SHARDED_OPTIMIZER_DIR"]

LAST, TRAINER_STATE = "last", "trainer.pt"
SHARDED_OPTIMIZER_DIR = "optimizer.dcp"  # train.checkpoint_format=sharded: the optimizer state as DCP shards

_WRITTEN = {"names": "under train.strategy=fsdp", "sharded": "under train.strategy=fsdp as shards (train.checkpoint_format=sharded)",
            "indices": "without fsdp"}
_WANTED = {"names": "shards the policy and writes full checkpoints", "indices": "does not shard",
           "sharded": "writes sharded checkpoints"}


def load_trainer_state(path: Path) -> dict:
    """``trainer.pt`` with ``torch.load(weights_only=True)``: tensors and plain containers only, so a
    checkpoint from someone else cannot run code when it loads."""
    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError as error:
        raise ValueError(f"{path} holds objects other than tensors and plain containers; refused (unpickling them "
                         f"could run code): {str(error).splitlines()[0]}") from None
    except (RuntimeError, EOFError) as error:
        raise ValueError(f"{path} is not a readable trainer state (truncated or corrupt?): {error}") from None


class Checkpointer:
    """Saves and restores one run directory's ``last/`` checkpoint (see the module docstring).

    Args:
        run_dir: the run directory (``checkpoint_dir``).
        dist: this process's place in a ``torchrun`` job; rank 0 writes (every rank writes its shards
            with ``sharded``), every rank reads.
        fsdp: the policy is sharded with ``fully_shard`` (its full state is gathered to save it).
        sharded: with ``fsdp``, write each rank's shards (DCP) instead of gathering.

    Example:
        >>> checkpointer = Checkpointer("runs/x")
        >>> checkpointer.save(policy.model, optimizer, {"step": 10, "history": []})
        >>> state = checkpointer.load(policy.model, optimizer, expect={"task": "PickCube"})
    """

    def __init__(self, run_dir: str | Path, dist: Distributed | None = None, *, fsdp: bool = False, sharded: bool = False):
        self.run_dir, self.dist, self.fsdp, self.sharded = Path(run_dir), dist or Distributed(), fsdp, sharded
        if sharded and not fsdp:
            raise ValueError("train.checkpoint_format=sharded writes each process's shards of a sharded policy: it needs "
                             "train.strategy=fsdp under torchrun with 2 or more processes (here: "
                             f"{self.dist.world_size} process(es) without fsdp); use train.checkpoint_format=full")

    @property
    def last(self) -> Path:
        return self.run_dir / LAST

    @property
    def optimizer_format(self) -> str:
        return ("sharded" if self.sharded else "names") if self.fsdp else "indices"

    # -- saving -----------------------------------------------------------------------------------

    def save(self, model, optimizer: torch.optim.Optimizer, state: dict, *, published: dict | None = None,
             extras: Sequence[Callable[[Path], None]] = ()) -> Path | None:
        """Write ``last/`` atomically: ``model`` as ``policy/`` (``published``: other weights to publish,
        e.g. a moving average), ``state`` with the optimizer's as ``trainer.pt``, then each of ``extras``
        given the staging directory. Returns ``last/`` (``None`` on the ranks that do not write). Under
        ``fsdp`` a collective: every rank calls it."""
        if self.sharded:
            return self._save_sharded(model, optimizer, state, extras)
        # keyed by parameter index (one process, ddp) or by parameter name (fsdp's gathered full state)
        weights, optimizer_state = full_state_dicts(model, optimizer) if self.fsdp else (None, optimizer.state_dict())
        if not self.dist.is_main:
            return None
        staging = Path(tempfile.mkdtemp(prefix=".ckpt-", dir=self.run_dir))
        model.save_pretrained(staging / "policy", state_dict=published if published is not None else weights)
        self._write_state(staging, state, optimizer_state, optimizer, extras)
        return replace_directory(staging, self.last)

    def _save_sharded(self, model, optimizer, state: dict, extras) -> Path | None:
        """``checkpoint_format=sharded``: rank 0 makes the staging directory and writes what is not
        sharded (config, tokenizers, ``trainer.pt`` without the optimizer); every rank writes its shards
        of the weights (``policy/model.dcp``) and of the optimizer state (``optimizer.dcp``) into it;
        rank 0 renames it into place once all have written."""
        import torch.distributed as dist

        from crl.modules.vla import SHARDED_WEIGHTS_DIR

        staging = [str(Path(tempfile.mkdtemp(prefix=".ckpt-", dir=self.run_dir)))] if self.dist.is_main else [None]
        dist.broadcast_object_list(staging, src=0)
        staging = Path(staging[0])
        if self.dist.is_main:
            model.save_pretrained(staging / "policy", weights=False)
        self.dist.barrier()
        save_sharded(model, optimizer, staging / "policy" / SHARDED_WEIGHTS_DIR, staging / SHARDED_OPTIMIZER_DIR)
        self.dist.barrier()  # every rank's shards are on disk
        if not self.dist.is_main:
            return None
        self._write_state(staging, state, None, optimizer, extras)
        return replace_directory(staging, self.last)

    def _write_state(self, staging: Path, state: dict, optimizer_state: dict | None, optimizer, extras) -> None:
        torch.save({**state, "optimizer": optimizer_state,
                    "optimizer_format": self.optimizer_format,  # indices, names (fsdp, gathered) or sharded (optimizer.dcp/)
                    "optimizer_groups": len(optimizer.param_groups)}, staging / TRAINER_STATE)
        for extra in extras:
            extra(staging)

    # -- resuming ---------------------------------------------------------------------------------

    def recover(self) -> None:
        """Rank 0 completes a save cut off between its two renames and removes saves cut off
        before them; every rank waits, so that all read the same checkpoint afterwards."""
        if self.dist.is_main:
            recover_directory(self.last)
            for staging in self.run_dir.glob(".ckpt-*"):  # incomplete
                shutil.rmtree(staging, ignore_errors=True)
        self.dist.barrier()

    def exists(self) -> bool:
        """Whether ``last/`` holds a checkpoint to resume. A ``last/`` without ``trainer.pt`` is refused:
        resuming from step 0 would later write over the run it holds."""
        if not self.last.exists():
            return False
        if not (self.last / TRAINER_STATE).is_file():
            raise FileNotFoundError(f"{self.last} holds no {TRAINER_STATE}: it is not a checkpoint this run can resume, and "
                                    "starting from step 0 would overwrite it. Move it away (its policy/ loads alone with "
                                    "from_pretrained, or as init=), or choose another checkpoint_dir")
        return True

    def load(self, model, optimizer: torch.optim.Optimizer, *, expect: dict, ema=None, ema_decay: float = 0.0) -> dict | None:
        """Restore ``last/`` into ``model`` (and ``ema``, the moving average's ``AveragedModel``) and
        ``optimizer`` after checking it is this run's: the same policy config, the values of ``expect``
        (e.g. ``{"task": ..., "tasks": ...}``; a key the checkpoint lacks passes), optimizer format,
        moving average (``ema_decay``: this run's, for the message) and parameter groups. Returns the saved ``trainer.pt`` state (``None``: nothing
        to resume). Call :meth:`recover` first."""
        from crl.modules.vla import SHARDED_WEIGHTS_DIR

        if not self.exists():
            return None
        state = load_trainer_state(self.last / TRAINER_STATE)
        saved_format = state.get("optimizer_format", "indices")
        # the model's own class reads it (a Compressor-VLA, or a phase's other learner: crl.finetune's residual agent);
        # a sharded checkpoint's weights are read into this run's shards below, never whole into each rank
        loaded = type(model).from_pretrained(self.last / "policy", load_weights=saved_format != "sharded")
        differences = model.config.differences(loaded.config)
        if differences:
            raise ValueError(f"{self.last} holds a different policy than this run builds ({'; '.join(differences)}): "
                             "resume with the settings it was trained with, or use another checkpoint_dir")
        self._check_expected(state, expect)
        if saved_format != self.optimizer_format:
            raise ValueError(f"{self.last} was written {_WRITTEN[saved_format]} and this run {_WANTED[self.optimizer_format]} "
                             "(fsdp shards only under torchrun with 2 or more processes; train.checkpoint_format): resume it the "
                             "way it was written, or start another checkpoint_dir from its policy (init=)")
        if (ema is not None) != ("iterate" in state):
            raise ValueError(f"{self.last} was trained {'with' if 'iterate' in state else 'without'} a moving average of its "
                             f"weights and this run has train.ema_decay={ema_decay}: resume it with the setting it was trained "
                             "with, or start another checkpoint_dir from its policy (init=)")
        saved_groups = state.get("optimizer_groups") or len(state["optimizer"]["param_groups"])
        groups = len(optimizer.param_groups)
        if saved_groups != groups:
            raise ValueError(f"{self.last} holds an optimizer with {saved_groups} parameter group(s); this run has {groups} "
                             "(no weight decay on biases, norms, queries and FiLM; optim.backbone_lr): resume it with the crl "
                             "version that wrote it, or start another checkpoint_dir from its policy")
        if state.get("optimizer") is not None:  # the tensors of each group: a model that trains other parameters
            saved_sizes = [len(g["params"]) for g in state["optimizer"]["param_groups"]]
            sizes = [len(g["params"]) for g in optimizer.param_groups]
            if saved_sizes != sizes:
                names = [g.get("name", str(i)) for i, g in enumerate(optimizer.param_groups)]
                raise ValueError(f"{self.last} holds an optimizer of {saved_sizes} tensors in its groups {names}; this run trains "
                                 f"{sizes}: the model's trainable parameters differ (e.g. a residual run written before commit "
                                 "d1c97ad with finetune.learn_std=false learnt its temperature, which is fixed since): resume it "
                                 "with the crl version that wrote it, or start another checkpoint_dir from its policy")
        if ema is not None:  # policy/ holds the average; trainer.pt the iterate that training resumes from
            ema.module.load_state_dict(loaded.state_dict())
            ema.n_averaged.copy_(state["ema_updates"])
            model.load_state_dict(state["iterate"])
        elif not self.fsdp:
            model.load_state_dict(loaded.state_dict())  # into this run's tensors, on its device
        # the vocabulary the weights were trained with, whatever the default tokenizer is today
        for target in (model, *((ema.module,) if ema is not None else ())) if hasattr(loaded, "tokenizer") else ():
            target.tokenizer, target.instructions = loaded.tokenizer, loaded.instructions
        if self.sharded:  # each rank reads the parts of its own shards, whatever the number of ranks that wrote them
            load_sharded(model, optimizer, self.last / "policy" / SHARDED_WEIGHTS_DIR, self.last / SHARDED_OPTIMIZER_DIR)
        elif self.fsdp:  # each rank keeps its shard of the full weights and moments
            load_full_state_dicts(model, optimizer, loaded.state_dict(), state["optimizer"])
        else:
            optimizer.load_state_dict(state["optimizer"])
        return state

    def _check_expected(self, state: dict, expect: dict) -> None:
        task = expect.get("task")
        if task is not None and state.get("task", task) != task:
            raise ValueError(f"{self.last} is a checkpoint of task {state['task']}, not {task}: use another checkpoint_dir")
        tasks = expect.get("tasks")
        if state.get("tasks") and tasks is not None and tuple(state["tasks"]) != tuple(tasks):
            raise ValueError(f"{self.last} was trained on {task}'s tasks {state['tasks']}, not {list(tasks)} "
                             "(env.tasks): use another checkpoint_dir")
        for name, value in expect.items():
            if name not in ("task", "tasks") and name in state and state[name] != value:
                raise ValueError(f"{self.last} was written with {name}={state[name]!r}; this run has {name}={value!r}: "
                                 "resume it with the setting it was written with, or use another checkpoint_dir")
