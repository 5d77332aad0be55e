"""Training: one loop (:class:`Trainer`) for every phase, and behaviour cloning composed on it.

- :mod:`crl.training.loop`: the loop, its :class:`Callback` hooks and the :class:`Collection` step;
- :mod:`crl.training.updater`: AdamW groups, the paper's schedule, clipping, the moving average;
- :mod:`crl.training.bc`: the demo buffer, row preparation and the callbacks of a BC run;
- :mod:`crl.training.diagnostics`: gradient norms per module, the instruction's and proprio's effects;
- :mod:`crl.training.config`: ``train.*`` / ``optim.*`` and ``curriculum.*``;
- :mod:`crl.training.history`: ``history.csv`` and the training curve.

Checkpoints: :class:`crl.checkpoint.Checkpointer`. DAgger: :class:`crl.correction.DAgger`.
"""

from crl.training.bc import (Checkpoints, DemoRows, FirstStepsCurriculum, InstructionCheck, KeepPolicy, Validation,
                             behaviour_cloning_trainer, random_shift)
from crl.training.config import CurriculumConfig, TrainConfig
from crl.training.diagnostics import Diagnostics, instruction_effect, module_grad_norms, state_effects
from crl.training.history import plot_history, write_history_csv
from crl.training.loop import Callback, Collection, Trainer
from crl.training.updater import Updater, paper_schedule, parameter_groups

__all__ = ["Trainer", "Callback", "Collection", "Updater", "TrainConfig", "CurriculumConfig", "behaviour_cloning_trainer",
           "DemoRows", "random_shift", "Diagnostics", "FirstStepsCurriculum", "InstructionCheck", "Validation", "Checkpoints",
           "KeepPolicy", "paper_schedule", "parameter_groups", "module_grad_norms", "instruction_effect", "state_effects",
           "write_history_csv", "plot_history"]
