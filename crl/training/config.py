"""The training loop's settings (``optim.*``, ``train.*``) and the demo curriculum's (``curriculum.*``)."""

from __future__ import annotations

from dataclasses import dataclass

from crl.distributed import CHECKPOINT_FORMATS, PRECISIONS, STRATEGIES
from crl.evaluation import VALIDATION_SEED_BASE

__all__ = ["TrainConfig", "CurriculumConfig", "FIRST_STEPS_UNTIL_WORDS"]

FIRST_STEPS_UNTIL_WORDS = "instruction"  # curriculum.first_steps_until: end the first-steps share once the words are used


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping of any training phase (``optim.*``, ``train.*`` in ``configs/bc.yaml``)."""

    steps: int = 10_000
    batch_size: int = 64
    lr: float = 5e-4
    weight_decay: float = 0.01
    warmup_steps: int = 500
    decay_at: float = 2 / 3  # the paper: 5e-4 -> 5e-5 after 100k of 150k steps
    decay_factor: float = 0.1
    grad_clip: float = 1.0
    random_shift: int = 4  # pixels of random-shift augmentation (DrQ); 0 disables
    log_every: int = 50
    eval_every: int = 2_000
    eval_episodes: int = 10  # 0: no evaluation inside the loop (the caller evaluates)
    eval_seed: int = VALIDATION_SEED_BASE  # the in-training evaluations' first seed (not the final evaluation's)
    checkpoint_every: int = 1_000
    replan_interval: int | None = None
    precision: str = "fp32"  # or "bf16": autocast for the forward and loss (the 7B config's)
    backbone_lr: float | None = None  # the pretrained vision tower's and LLM's rate (under LoRA); None: lr
    fused: bool = True  # fused AdamW where available (crl.training.updater.adamw); False: the per-tensor loop
    strategy: str = "ddp"  # under torchrun: ddp (whole policy per rank) or fsdp (sharded; crl.distributed)
    checkpoint_format: str = "full"  # under fsdp: full (gathered to rank 0) or sharded (each rank's shards, DCP)
    ema_decay: float = 0.0  # > 0: evaluate and publish an exponential moving average of the weights; 0: the last iterate
    keep_every: int | None = None  # N: also keep the policy of every N-th step in steps/step-<N>/ (None: last/ only)

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "eval_every", "checkpoint_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}={getattr(self, name)} must be positive")
        if self.lr <= 0:
            raise ValueError(f"optim.lr={self.lr} must be positive")
        if self.backbone_lr is not None and self.backbone_lr <= 0:
            raise ValueError(f"optim.backbone_lr={self.backbone_lr} must be positive (or null: optim.lr)")
        if self.precision not in PRECISIONS:
            raise ValueError(f"train.precision={self.precision!r}; expected one of {list(PRECISIONS)}")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"train.strategy={self.strategy!r}; expected one of {list(STRATEGIES)}")
        if self.checkpoint_format not in CHECKPOINT_FORMATS:
            raise ValueError(f"train.checkpoint_format={self.checkpoint_format!r}; expected one of {list(CHECKPOINT_FORMATS)}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"train.ema_decay={self.ema_decay} must be in [0, 1) (e.g. 0.999; 0 turns the average off)")
        if self.keep_every is not None and self.keep_every <= 0:
            raise ValueError(f"train.keep_every={self.keep_every} must be positive (or null: keep only the last checkpoint)")


@dataclass
class CurriculumConfig:
    """What behaviour cloning draws and how it rewrites rows over a run (``curriculum.*``,
    ``configs/curriculum/``): the colour suite's first-steps oversampling, recolouring, synonyms and
    word dropout, and the check that the policy reads the words. The defaults change nothing.
    :meth:`check` validates the fields that depend on the run's length."""

    first_steps_share: float = 0.0  # > 0: this share of the draws from the rows of each demo's first ``first_steps`` steps
    first_steps: int = 4  # (with frames every 4 steps: each demo's first frame only)
    first_steps_until: int | str | None = None  # N: ``first_steps_share`` holds for steps < N (None: throughout); "instruction":
    # until the policy uses the words (the mean instruction_effect of the last 5 log rows reaches instruction_check_min)
    first_steps_after: float = 0.0  # the first-steps share from first_steps_until on (0: every row equally likely)
    recolour_share: float = 0.0  # the colour suite: this share of rows with the cubes' colours permuted (crl.data.recolour)
    recolour_from: int = 0  # the first step whose batches go through the augmentation (plain rows before it)
    synonym_share: float = 0.0  # the colour suite: this share of rows with their colour words replaced by training synonyms
    word_dropout: float = 0.0  # the colour suite: each word of a row's instruction but its colour words dropped with this chance
    instruction_check_at: int | None = None  # N: at step N, warn if the logged instruction_effect is still below the next
    instruction_check_min: float = 0.05  # (mean of the last 5 log rows): the plateau where the words are never read

    def __post_init__(self):
        if not 0.0 <= self.first_steps_share < 1.0:
            raise ValueError(f"curriculum.first_steps_share={self.first_steps_share} must be in [0, 1) (0: every row equally likely)")
        for name in ("recolour_share", "synonym_share", "word_dropout"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"curriculum.{name}={getattr(self, name)} must be in [0, 1] (0: every row as the demos have it)")
        if self.first_steps < 1:
            raise ValueError(f"curriculum.first_steps={self.first_steps} must be >= 1")
        if self.first_steps_until is not None and not self.first_steps_share:
            raise ValueError(f"curriculum.first_steps_until={self.first_steps_until} ends an oversampling that "
                             "curriculum.first_steps_share=0 never starts: set a share, or first_steps_until=null")
        if not 0.0 <= self.first_steps_after < 1.0:
            raise ValueError(f"curriculum.first_steps_after={self.first_steps_after} must be in [0, 1) (0: every row equally likely)")
        if self.first_steps_after and self.first_steps_until is None:
            raise ValueError(f"curriculum.first_steps_after={self.first_steps_after} is the share from curriculum.first_steps_until "
                             "on, which is null (the first share holds throughout): set first_steps_until")

    @property
    def augments(self) -> bool:
        """Whether any row is rewritten (recoloured, synonyms, dropped words)."""
        return bool(self.recolour_share or self.synonym_share or self.word_dropout)

    def check(self, steps: int) -> CurriculumConfig:
        """The fields that name a step, against a run of ``steps`` steps; returns itself."""
        if not 0 <= self.recolour_from < steps:
            raise ValueError(f"curriculum.recolour_from={self.recolour_from} must be in [0, train.steps={steps}) "
                             "(the first step whose rows are recoloured; 0: from the start)")
        if self.first_steps_until is not None and self.first_steps_until != FIRST_STEPS_UNTIL_WORDS and not (
                isinstance(self.first_steps_until, int) and 0 < self.first_steps_until < steps):
            raise ValueError(f"curriculum.first_steps_until={self.first_steps_until!r} must be a step in (0, train.steps={steps}) "
                             f"(the first step drawn with curriculum.first_steps_after), {FIRST_STEPS_UNTIL_WORDS!r} (until the "
                             "policy uses the words), or null (the share holds throughout)")
        if self.instruction_check_at is not None and not 0 < self.instruction_check_at <= steps:
            raise ValueError(f"curriculum.instruction_check_at={self.instruction_check_at} must be in (0, train.steps={steps}] "
                             "(or null: no check)")
        return self
