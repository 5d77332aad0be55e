"""Losses, as TorchRL LossModules."""

from crl.objectives.bc import ChunkBCLoss

__all__ = ["ChunkBCLoss"]
