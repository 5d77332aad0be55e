"""Where training runs: the device, the precision, and data parallelism under ``torchrun``.

Nothing here is a launcher: ``torchrun --nproc_per_node=N scripts/bc.py ...`` starts the processes
and sets ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT``;
:meth:`Distributed.from_environment` joins the process group they describe (gloo on CPU, NCCL on
CUDA) and the training loop (:class:`~crl.training.Trainer`) wraps its losses in ``DistributedDataParallel``.

How a global batch is split: every rank draws the same global batch (the sampler's generator is
seeded alike on every rank) and trains on its own contiguous slice of it (:meth:`Distributed.shard`),
the idea of ``torch.utils.data.DistributedSampler`` applied to a sampler that draws with
replacement. DDP averages the slices' gradients, so N processes take the step one process takes
on the whole batch.

Two strategies (``train.strategy``): ``ddp`` (each rank holds the whole policy; gradients
all-reduced) and ``fsdp`` (PyTorch's ``fully_shard``: each transformer block of the LLM, the
vision towers and the text encoder is one unit, the rest of the policy the root; each rank holds
1/N of every parameter, gradient and AdamW moment, and all-gathers a unit's weights for its forward
and backward). Under ``fsdp`` a checkpoint is written one of two ways (``train.checkpoint_format``):

- ``full`` (default): the full weights and optimizer state are gathered to rank 0's CPU
  (:func:`full_state_dicts`) and written as one process writes them: ``model.safetensors``;
- ``sharded``: each rank writes its own shards with ``torch.distributed.checkpoint`` (DCP), nothing
  is gathered, so a policy too large for one process's memory still checkpoints
  (:func:`save_sharded`): ``policy/model.dcp/`` and ``optimizer.dcp/``. ``from_pretrained`` reads
  ``model.dcp/`` in one process (DCP assembles the full tensors), and a resume reads it back into
  each rank's shards, for any number of processes (DCP reshards). Every rank must see the run
  directory (one machine, or a shared filesystem across nodes).

A run without fsdp refuses an fsdp checkpoint (its optimizer state is keyed by name, or sharded).
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["resolve_device", "PRECISIONS", "STRATEGIES", "autocast", "Distributed", "transformer_blocks", "fully_shard_policy",
           "full_state_dicts", "load_full_state_dicts", "CHECKPOINT_FORMATS", "save_sharded", "load_sharded"]

#: ``train.precision`` values: full fp32, or bf16 autocast (weights and optimizer state stay fp32)
PRECISIONS = ("fp32", "bf16")
#: ``train.strategy`` values under torchrun (one process trains the whole policy either way)
STRATEGIES = ("ddp", "fsdp")
#: ``train.checkpoint_format`` values: gathered to rank 0 (``full``), or each rank's shards (``sharded``, fsdp only)
CHECKPOINT_FORMATS = ("full", "sharded")


def transformer_blocks(module: torch.nn.Module) -> list[torch.nn.Module]:
    """The repeated blocks of every transformers model inside ``module``: the classes each model
    names in ``_no_split_modules`` (e.g. ``LlamaDecoderLayer``), which is how Hugging Face's own
    FSDP integration picks its units."""
    names: set[str] = set()
    for sub in module.modules():
        names.update(getattr(sub, "_no_split_modules", None) or ())
    return [sub for sub in module.modules() if type(sub).__name__ in names]


def fully_shard_policy(policy: torch.nn.Module) -> int:
    """Shard ``policy`` in place with ``fully_shard``: every transformer block a unit, the policy
    the root (what the loss calls, so the root's weights are gathered for each forward). Returns
    the number of blocks. Build the loss after this: TorchRL losses keep references to the
    parameters they are given, and sharding replaces them."""
    from torch.distributed.fsdp import fully_shard

    blocks = transformer_blocks(policy)
    for block in reversed(blocks):  # innermost first, should a block class ever contain another
        fully_shard(block)
    fully_shard(policy)
    return len(blocks)


def full_state_dicts(model: torch.nn.Module, optimizer: torch.optim.Optimizer | None = None) -> tuple[dict, dict | None]:
    """The full (unsharded) weights and, given ``optimizer``, its state (keyed by parameter name) of
    a sharded ``model``, on the CPU of rank 0 (empty elsewhere): a collective, every rank calls it."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    weights = get_model_state_dict(model, options=options)
    return weights, get_optimizer_state_dict(model, optimizer, options=options) if optimizer is not None else None


def load_full_state_dicts(model: torch.nn.Module, optimizer: torch.optim.Optimizer, weights: dict, optimizer_state: dict | None) -> None:
    """Load full weights (and optimizer state, as :func:`full_state_dicts` gives it) into a sharded
    ``model`` and its optimizer: each rank keeps its shard."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict, set_optimizer_state_dict

    options = StateDictOptions(full_state_dict=True)
    set_model_state_dict(model, weights, options=options)
    if optimizer_state is not None:
        set_optimizer_state_dict(model, optimizer, optimizer_state, options=options)


def save_sharded(model: torch.nn.Module, optimizer: torch.optim.Optimizer | None, weights_dir: Path, optimizer_dir: Path | None) -> None:
    """Write a sharded ``model``'s weights (and its optimizer's state) with DCP, each rank its own
    shards: a collective, every rank calls it with the same directories."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_model_state_dict, get_optimizer_state_dict

    dcp.save(get_model_state_dict(model), checkpoint_id=str(weights_dir))
    if optimizer is not None:
        dcp.save(get_optimizer_state_dict(model, optimizer), checkpoint_id=str(optimizer_dir))


def load_sharded(model: torch.nn.Module, optimizer: torch.optim.Optimizer | None, weights_dir: Path, optimizer_dir: Path | None) -> None:
    """Read what :func:`save_sharded` wrote into a sharded ``model`` (and optimizer), each rank
    reading the parts of its own shards, whatever the number of processes that wrote them."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import (get_model_state_dict, get_optimizer_state_dict, set_model_state_dict,
                                                         set_optimizer_state_dict)

    weights = get_model_state_dict(model)
    dcp.load(weights, checkpoint_id=str(weights_dir))
    set_model_state_dict(model, weights)
    if optimizer is not None:
        state = get_optimizer_state_dict(model, optimizer)
        dcp.load(state, checkpoint_id=str(optimizer_dir))
        set_optimizer_state_dict(model, optimizer, state)


def resolve_device(name: str, *, local_rank: int = 0) -> torch.device:
    """``device=`` -> a ``torch.device``: ``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (the GPU when
    there is one). Under torchrun, ``cuda`` means this process's GPU, ``cuda:LOCAL_RANK``.

    Example:
        >>> resolve_device("auto")  # device(type='cpu') on a machine without a GPU
    """
    name = str(name)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device={name!r} is not a device; expected cpu, cuda, cuda:N or auto") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device={name!r}: crl trains on cpu or cuda; expected cpu, cuda, cuda:N or auto")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r}: no CUDA device is visible here (torch.cuda.is_available() is False); "
                             "use device=cpu, or device=auto to take the GPU only where there is one")
        index = local_rank if device.index is None else device.index
        if index >= torch.cuda.device_count():
            raise ValueError(f"device={name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        device = torch.device("cuda", index)
    return device


def autocast(device: torch.device, precision: str):
    """The autocast context of ``train.precision``: bf16 matmuls where the device supports them."""
    if precision not in PRECISIONS:
        raise ValueError(f"train.precision={precision!r}; expected one of {list(PRECISIONS)}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


@dataclass
class Distributed:
    """This process's place in a data-parallel job (one process: rank 0 of 1, nothing initialised)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")  # where collectives run: this rank's GPU under NCCL

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that logs, evaluates and checkpoints."""
        return self.rank == 0

    @classmethod
    def from_environment(cls, device_name: str = "cpu") -> Distributed:
        """Join the process group torchrun describes in the environment; one process when it set none.

        The backend follows the device: NCCL for CUDA, gloo for CPU. The timeout is an hour: the
        other ranks wait at their next gradient all-reduce while rank 0 evaluates.
        """
        world_size = int(os.environ.get("WORLD_SIZE", "1"))
        if world_size <= 1:
            return cls()
        import torch.distributed as dist

        rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
        device = resolve_device(device_name, local_rank=local_rank)
        if device.type == "cuda":
            torch.cuda.set_device(device)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=datetime.timedelta(hours=1))
        return cls(rank=rank, world_size=world_size, local_rank=local_rank, device=device)

    def check_batch(self, batch_size: int) -> None:
        if batch_size % self.world_size:
            raise ValueError(f"optim.batch_size={batch_size} (the global batch) must be divisible by the "
                             f"{self.world_size} processes of this job")

    def shard(self, batch):
        """This rank's contiguous slice of a global batch (the whole batch in one process)."""
        if not self.enabled:
            return batch
        size = batch.shape[0] // self.world_size
        return batch[self.rank * size : (self.rank + 1) * size]

    def mean(self, value: float) -> float:
        """The mean of a scalar over ranks (the global batch's loss, logged as one process logs it)."""
        if not self.enabled:
            return value
        import torch.distributed as dist

        tensor = torch.tensor([value], dtype=torch.float64, device=self.device)
        dist.all_reduce(tensor)
        return float(tensor) / self.world_size

    def gather(self, rows):
        """Every rank's ``rows`` (a TensorDict on the CPU), concatenated in rank order, on every rank:
        what each rank collected, so that every rank extends its buffer alike (one process: ``rows``).

        Through ``all_gather_object`` (pickled, on gloo and NCCL alike): a round's rows are megabytes,
        gathered once per round, not per step."""
        if not self.enabled:
            return rows
        import torch.distributed as dist

        parts = [None] * self.world_size
        dist.all_gather_object(parts, rows)
        return torch.cat([part for part in parts if part.shape[0]] or parts[:1])  # a rank with no rows (self-imitation) adds none

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            dist.barrier()

    def close(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()
