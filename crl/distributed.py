"""Where training runs: the device, the precision, and data parallelism under ``torchrun``.

Nothing here is a launcher: ``torchrun --nproc_per_node=N scripts/bc.py ...`` starts the processes
and sets ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT``;
:meth:`Distributed.from_environment` joins the process group they describe (gloo on CPU, NCCL on
CUDA) and :class:`~crl.trainer.BCTrainer` wraps its loss in ``DistributedDataParallel``.

How a global batch is split: every rank draws the same global batch (the sampler's generator is
seeded alike on every rank) and trains on its own contiguous slice of it (:meth:`Distributed.shard`),
the idea of ``torch.utils.data.DistributedSampler`` applied to a sampler that draws with
replacement. DDP averages the slices' gradients, so N processes take the step one process takes
on the whole batch.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch

__all__ = ["resolve_device", "PRECISIONS", "autocast", "Distributed"]

#: ``train.precision`` values: full fp32, or bf16 autocast (weights and optimizer state stay fp32)
PRECISIONS = ("fp32", "bf16")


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
        return torch.cat(parts)

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            dist.barrier()

    def close(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()
