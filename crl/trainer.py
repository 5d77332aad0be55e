"""The behaviour-cloning loop: sample demos, step AdamW, evaluate in closed loop, log, checkpoint.

Checkpoints are written atomically (a complete directory renamed over the last one), hold the
policy (``save_pretrained``) plus the optimizer, scheduler, RNG states and history, and a run
started with the same ``checkpoint_dir`` resumes from the last one at the saved step.
"""

from __future__ import annotations

import csv
import random
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch
from tensordict import NonTensorStack, TensorDictBase
from torchrl.data import RandomSampler, ReplayBuffer, TensorStorage
from tqdm import tqdm

from crl import keys
from crl.data.dataset import DemoDataset
from crl.data.instructions import instruction_variants
from crl.data.samplers import WeightedSampler, first_steps_weights
from crl.distributed import (CHECKPOINT_FORMATS, PRECISIONS, STRATEGIES, Distributed, autocast, full_state_dicts, fully_shard_policy,
                             load_full_state_dicts, load_sharded, save_sharded)
from crl.envs.tasks import is_suite
from crl.evaluation import EVAL_SEED_BASE, VALIDATION_SEED_BASE, evaluate, evaluate_suite, format_rates, with_task_success
from crl.io import recover_directory, replace_directory, save_figure
from crl.modules.policy import CompressorVLAPolicy
from crl.modules.vla import SHARDED_WEIGHTS_DIR, CompressorVLA
from crl.objectives import ChunkBCLoss

__all__ = ["TrainConfig", "BCTrainer", "paper_schedule", "parameter_groups", "module_grad_norms", "instruction_effect", "state_effects", "random_shift", "write_history_csv", "plot_history"]

LAST, TRAINER_STATE, KEPT_DIR = "last", "trainer.pt", "steps"
FIRST_STEPS_UNTIL_WORDS = "instruction"  # train.first_steps_until: end the first-steps share once the words are used
INSTRUCTION_CHECK_ROWS = 5  # log rows whose instruction_effect the check and that switch average
SHARDED_OPTIMIZER_DIR = "optimizer.dcp"  # train.checkpoint_format=sharded: the optimizer state as DCP shards


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping (``optim.*``, ``train.*`` in ``configs/bc.yaml``)."""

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
    eval_episodes: int = 10  # 0: no evaluation inside run() (the caller evaluates)
    eval_seed: int = VALIDATION_SEED_BASE  # the in-training evaluations' first seed (not the final evaluation's)
    checkpoint_every: int = 1_000
    replan_interval: int | None = None
    precision: str = "fp32"  # or "bf16": autocast for the forward and loss (the 7B config's)
    backbone_lr: float | None = None  # the pretrained vision tower's and LLM's rate (under LoRA); None: lr
    strategy: str = "ddp"  # under torchrun: ddp (whole policy per rank) or fsdp (sharded; crl.distributed)
    checkpoint_format: str = "full"  # under fsdp: full (gathered to rank 0) or sharded (each rank's shards, DCP)
    ema_decay: float = 0.0  # > 0: evaluate and publish an exponential moving average of the weights; 0: the last iterate
    keep_every: int | None = None  # N: also keep the policy of every N-th step in steps/step-<N>/ (None: last/ only)
    first_steps_share: float = 0.0  # > 0: this share of the draws from the rows of each demo's first ``first_steps`` steps
    first_steps: int = 4  # (with frames every 4 steps: each demo's first frame only)
    first_steps_until: int | str | None = None  # N: ``first_steps_share`` holds for steps < N (None: throughout); "instruction":
    # until the policy uses the words (the mean instruction_effect of the last 5 log rows reaches instruction_check_min)
    first_steps_after: float = 0.0  # the first-steps share from first_steps_until on (0: every row equally likely)
    recolour_share: float = 0.0  # the colour suite: this share of rows with the cubes' colours permuted (crl.data.recolour)
    recolour_from: int = 0  # the first step whose batches go through ``augment`` (a curriculum: plain rows before it)
    synonym_share: float = 0.0  # the colour suite: this share of rows with their colour words replaced by training synonyms
    word_dropout: float = 0.0  # the colour suite: each word of a row's instruction but its colour words dropped with this chance
    instruction_check_at: int | None = None  # N: at step N, warn if the logged instruction_effect is still below the next
    instruction_check_min: float = 0.05  # (mean of the last 5 log rows): the policy ignores the words (a plateau; session 42)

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
        if not 0.0 <= self.first_steps_share < 1.0:
            raise ValueError(f"train.first_steps_share={self.first_steps_share} must be in [0, 1) (0: every row equally likely)")
        if not 0.0 <= self.recolour_share <= 1.0:
            raise ValueError(f"train.recolour_share={self.recolour_share} must be in [0, 1] (0: no row recoloured)")
        if not 0.0 <= self.synonym_share <= 1.0:
            raise ValueError(f"train.synonym_share={self.synonym_share} must be in [0, 1] (0: every row keeps its words)")
        if not 0.0 <= self.word_dropout <= 1.0:
            raise ValueError(f"train.word_dropout={self.word_dropout} must be in [0, 1] (0: every row keeps its words)")
        if self.first_steps < 1:
            raise ValueError(f"train.first_steps={self.first_steps} must be >= 1")
        if not 0 <= self.recolour_from < self.steps:
            raise ValueError(f"train.recolour_from={self.recolour_from} must be in [0, train.steps={self.steps}) "
                             "(the first step whose rows are recoloured; 0: from the start)")
        if self.first_steps_until is not None:
            if not self.first_steps_share:
                raise ValueError(f"train.first_steps_until={self.first_steps_until} ends an oversampling that "
                                 "train.first_steps_share=0 never starts: set a share, or first_steps_until=null")
            if self.first_steps_until != FIRST_STEPS_UNTIL_WORDS and not (
                    isinstance(self.first_steps_until, int) and 0 < self.first_steps_until < self.steps):
                raise ValueError(f"train.first_steps_until={self.first_steps_until!r} must be a step in (0, train.steps={self.steps}) "
                                 f"(the first step drawn with train.first_steps_after), {FIRST_STEPS_UNTIL_WORDS!r} (until the policy "
                                 "uses the words), or null (the share holds throughout)")
        if not 0.0 <= self.first_steps_after < 1.0:
            raise ValueError(f"train.first_steps_after={self.first_steps_after} must be in [0, 1) (0: every row equally likely)")
        if self.first_steps_after and self.first_steps_until is None:
            raise ValueError(f"train.first_steps_after={self.first_steps_after} is the share from train.first_steps_until on, "
                             "which is null (the first share holds throughout): set first_steps_until")
        if self.instruction_check_at is not None and not 0 < self.instruction_check_at <= self.steps:
            raise ValueError(f"train.instruction_check_at={self.instruction_check_at} must be in (0, train.steps={self.steps}] "
                             "(or null: no check)")
        if self.keep_every is not None and self.keep_every <= 0:
            raise ValueError(f"train.keep_every={self.keep_every} must be positive (or null: keep only the last checkpoint)")


def paper_schedule(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up from 10% of the rate, constant, then one step decay (the paper's shape)."""
    decay_step = int(cfg.decay_at * cfg.steps)

    def factor(step: int) -> float:
        if step < cfg.warmup_steps:
            return 0.1 + 0.9 * step / cfg.warmup_steps
        return cfg.decay_factor if step >= decay_step else 1.0

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


#: parameter-name parts that take no weight decay besides biases and norms (any tensor under 2-D):
#: the learnable queries (STC's and the action queries), FiLM and the position embeddings, as the
#: field leaves learned tokens and embeddings undecayed (timm's ``no_weight_decay``, nanoGPT)
NO_DECAY = ("queries", "film", "position", "norm")
#: the pretrained backbones' modules, which ``optim.backbone_lr`` applies to
BACKBONES = ("language_model.", "vision_tower.backbones.", "text_encoder.model.")


def parameter_groups(model: torch.nn.Module, *, lr: float, weight_decay: float, backbone_lr: float | None = None) -> list[dict]:
    """AdamW parameter groups: decay or not (see :data:`NO_DECAY`), backbone or not (see
    :data:`BACKBONES`); only trainable parameters, each in exactly one group, empty groups dropped.

    Example:
        >>> groups = parameter_groups(policy.model, lr=5e-4, weight_decay=0.01, backbone_lr=1e-4)
        >>> [g["name"] for g in groups]
        ['decay', 'no_decay', 'backbone_decay', 'backbone_no_decay']
    """
    groups = {name: [] for name in ("decay", "no_decay", "backbone_decay", "backbone_no_decay")}
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        decay = param.ndim >= 2 and not any(part in name.lower() for part in NO_DECAY)
        backbone = backbone_lr is not None and name.startswith(BACKBONES)
        groups[("backbone_" if backbone else "") + ("decay" if decay else "no_decay")].append(param)
    rates = {"decay": lr, "no_decay": lr, "backbone_decay": backbone_lr, "backbone_no_decay": backbone_lr}
    return [{"name": name, "params": params, "lr": rates[name], "weight_decay": 0.0 if name.endswith("no_decay") else weight_decay}
            for name, params in groups.items() if params]


def module_grad_norms(model: torch.nn.Module) -> dict[str, float]:
    """The gradient's L2 norm per module: the policy's top-level modules, the compressor's one level
    down (``compressor.stc``, ``compressor.src``), each parameter in one entry; parameters without
    a gradient are left out. Read the share of each path in the update (a plateaued path's norm
    stays near zero while the others' do not).

    Example:
        >>> sorted(module_grad_norms(policy.model))  # after a backward pass
        ['action_head', 'action_queries', 'compressor.src', 'compressor.stc', 'language_model', ...]
    """
    squares: dict[str, torch.Tensor] = {}
    for name, param in model.named_parameters():
        if param.grad is None:
            continue
        parts = name.split(".")
        module = ".".join(parts[:2]) if parts[0] == "compressor" and len(parts) > 2 else parts[0]
        squares[module] = squares.get(module, 0.0) + param.grad.detach().float().pow(2).sum()
    return {module: float(total.sqrt()) for module, total in squares.items()}


@torch.no_grad()
def instruction_effect(policy: CompressorVLAPolicy, batch: TensorDictBase, rows: int = 16) -> float | None:
    """How much the predicted chunk depends on the words: the mean absolute change of the normalised
    chunk when each of the first ``rows`` rows of ``batch`` gets the next row's instruction instead of
    its own (rows whose texts differ; action-standard-deviation units). About 0: the policy ignores the
    instruction, the plateau of a multi-instruction dataset where a policy fits the rows without the
    words; ``None`` where no two rows' texts differ or the rows are not the policy's input (token rows).

    Example:
        >>> instruction_effect(policy, batch)  # colour-suite batches (session 42): 0.01-0.03 on the plateau, 0.17-0.57 following
    """
    if keys.INSTRUCTION_KEY not in batch.keys() or any(key not in batch.keys(True) for key in policy.in_keys):
        return None
    sample = batch[: min(rows, batch.shape[0])]
    words = sample.get_non_tensor(keys.INSTRUCTION_KEY)  # one string for every row, or one per row
    texts = [words] * sample.shape[0] if isinstance(words, str) else list(words)
    others = texts[1:] + texts[:1]
    differ = torch.tensor([a != b for a, b in zip(texts, others)])
    if not differ.any():
        return None
    was_training = policy.training
    policy.eval()
    try:
        own = policy(sample.select(*policy.in_keys).copy()).get(keys.ACTION_CHUNK_NORMALIZED_KEY)
        swapped = sample.select(*policy.in_keys).copy()
        swapped.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(others))
        theirs = policy(swapped).get(keys.ACTION_CHUNK_NORMALIZED_KEY)
    finally:
        policy.train(was_training)
    change = (own - theirs).abs().flatten(1).mean(1)  # per row
    return float(change[differ.to(change.device)].mean())


@torch.no_grad()
def state_effects(policy: CompressorVLAPolicy, batch: TensorDictBase, columns: dict[str, Sequence[int]],
                  rows: int = 16) -> dict[str, float]:
    """Does the chunk read each proprio entry? Per entry of ``columns`` (a name -> its columns of the
    state, the dataset's ``meta["state_columns"]``): the mean absolute change of the normalised chunk
    when each of the first ``rows`` rows gets the next row's value of that entry, as
    :func:`instruction_effect` does for the words (rows whose values differ; nothing where none do,
    or where the policy reads no state or the rows are not its input).

    Example:
        >>> state_effects(policy, batch, {"qpos": range(9), "goal_pos": range(16, 19)})
        {'qpos': 0.41, 'goal_pos': 0.006}  # the colour suite's seed 0, session 43: it never reads the goal (grasps, never carries)
    """
    if keys.STATE_KEY not in policy.in_keys or any(key not in batch.keys(True) for key in policy.in_keys):
        return {}
    sample = batch[: min(rows, batch.shape[0])].select(*policy.in_keys).copy()
    state = sample.get(keys.STATE_KEY)
    was_training = policy.training
    policy.eval()
    effects = {}
    try:
        own = policy(sample.copy()).get(keys.ACTION_CHUNK_NORMALIZED_KEY)
        for name, cols in columns.items():
            cols = torch.as_tensor(list(cols), device=state.device)
            theirs = state.clone()
            theirs[:, cols] = state.roll(-1, 0)[:, cols]
            differ = (theirs[:, cols] != state[:, cols]).any(-1)
            if not differ.any():
                continue
            swapped = sample.copy()
            swapped.set(keys.STATE_KEY, theirs)
            change = (own - policy(swapped).get(keys.ACTION_CHUNK_NORMALIZED_KEY)).abs().flatten(1).mean(1)
            effects[name] = float(change[differ].mean())
    finally:
        policy.train(was_training)
    return effects


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Pad by replicating edges, then crop back at a random offset per image. (B, 3, H, W) uint8."""
    if pad <= 0:
        return images
    batch, _, height, width = images.shape
    padded = torch.nn.functional.pad(images.float(), (pad,) * 4, mode="replicate").to(images.dtype)
    dx = torch.randint(0, 2 * pad + 1, (batch,), generator=generator).tolist()
    dy = torch.randint(0, 2 * pad + 1, (batch,), generator=generator).tolist()
    return torch.stack([padded[i, :, y : y + height, x : x + width] for i, (x, y) in enumerate(zip(dx, dy))])


def load_trainer_state(path: Path) -> dict:
    """``trainer.pt`` with ``torch.load(weights_only=True)``: tensors and plain containers only, so a
    checkpoint from someone else cannot run code when it loads."""
    import pickle

    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError as error:
        raise ValueError(f"{path} holds objects other than tensors and plain containers; refused (unpickling them "
                         f"could run code): {str(error).splitlines()[0]}") from None
    except (RuntimeError, EOFError) as error:
        raise ValueError(f"{path} is not a readable trainer state (truncated or corrupt?): {error}") from None


class BCTrainer:
    """Train ``policy`` on ``dataset``; see :meth:`run`.

    Example:
        >>> trainer = BCTrainer(policy, dataset, TrainConfig(steps=100), run_dir="runs/x", task="PickCube")
        >>> summary = trainer.run()

    Args:
        buffer: where training rows are sampled from (anything with ``sample()``): by default the
            demos themselves; the correction phase passes demos plus its growing buffer.
        normalise: set the policy's normalisation statistics from ``dataset`` (BC); a correction
            phase keeps those the policy was trained with.
        loss: a TorchRL loss module; the step minimises the sum of its ``loss_*`` entries (TorchRL's
            convention). Default: :class:`~crl.objectives.ChunkBCLoss` on the whole policy.
        frozen: a part of the policy that does not train (no gradient, eval mode, out of the
            optimizer): the encoder, when rows hold its tokens instead of frames.
        augment: ``augment(batch, generator) -> batch`` on each sampled global batch, whose rows
            hold their instructions as text by then (before the random shift and the split over
            processes): e.g. :class:`~crl.data.recolour.CubeRecolour`, which changes a row's frames
            and words together, or :class:`~crl.data.instructions.InstructionSynonyms` (words only;
            a :class:`~crl.data.instructions.Chain` of both). Its draws come from the trainer's
            generator, so a resumed run repeats them. It runs from step ``cfg.recolour_from`` on (the
            steps before it train on the rows as they are). A text encoder's standardisation is
            fitted on the dataset's instructions and every synonym rewrite of them.

        device: where the policy, the batches and the loss live (the simulators of evaluation
            stay on the CPU; the policy moves their observations).
        dist: this process's place in a ``torchrun`` job (:class:`~crl.distributed.Distributed`):
            the loss runs under ``DistributedDataParallel`` (or, with ``cfg.strategy="fsdp"``, the
            policy is sharded with ``fully_shard``), each rank trains on its slice of the global
            batch, and only rank 0 logs, evaluates and writes checkpoints. Under ``fsdp`` every
            rank takes part in a checkpoint or an evaluation (the full weights are gathered to rank
            0, which evaluates an unsharded copy), and a custom ``loss`` is refused: it would hold
            the parameters that sharding replaces.

    With ``cfg.ema_decay > 0`` the trainer keeps an exponential moving average of the weights
    (``torch.optim.swa_utils.AveragedModel``, updated after every step, as diffusion policy and
    LeRobot do): evaluations run it and the checkpoint's ``policy/`` holds it (what
    ``from_pretrained`` loads), while ``trainer.pt`` keeps the last iterate that training resumes from.

    Attributes:
        checkpoint_extras: ``None`` or a callable given each checkpoint's staging directory before
            it is renamed into place, to save more state in the same atomic step (a correction
            buffer, the round reached).
    """

    def __init__(self, policy: CompressorVLAPolicy, dataset: DemoDataset, cfg: TrainConfig, *, run_dir, task: str,
                 tasks: Sequence[str] | None = None, seed: int = 0, logger=None, env_kwargs: dict | None = None, eval_processes: int = 1,
                 buffer=None, normalise: bool = True, loss=None, frozen: torch.nn.Module | None = None,
                 augment: Callable[[TensorDictBase, torch.Generator], TensorDictBase] | None = None,
                 device: torch.device | str = "cpu", dist: Distributed | None = None):
        self.policy, self.dataset, self.cfg, self.task, self.seed = policy, dataset, cfg, task, seed
        self.augment = augment
        self.tasks = tuple(tasks) if tasks is not None else None  # a suite's tasks evaluated (None: all of them)
        self.env_kwargs, self.eval_processes = env_kwargs or {}, eval_processes
        self.device, self.dist = torch.device(device), dist or Distributed()
        self.dist.check_batch(cfg.batch_size)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.logger = logger
        if normalise:
            policy.model.set_normalization(**dataset.stats)
            # on every phrasing the batches can show: the synonyms an augment writes too
            policy.model.fit_instruction_standardisation(instruction_variants(dataset.instructions, augment))
        self.fsdp = self.dist.enabled and cfg.strategy == "fsdp"
        self.sharded = cfg.checkpoint_format == "sharded"
        if self.sharded and not self.fsdp:
            raise ValueError("train.checkpoint_format=sharded writes each process's shards of a sharded policy: it needs "
                             "train.strategy=fsdp under torchrun with 2 or more processes (here: "
                             f"strategy={cfg.strategy}, {self.dist.world_size} process(es)); use train.checkpoint_format=full")
        if not self.fsdp:  # fully_shard moves each rank's shards to its device instead: never the whole policy there
            policy.to(self.device)
        self.frozen = frozen
        if frozen is not None:
            frozen.requires_grad_(False)
        if self.fsdp:
            if loss is not None:
                raise ValueError("train.strategy=fsdp shards the policy before its loss is built, and a loss given ready-made "
                                 "holds the unsharded parameters (replay=tokens' decoder loss is one): use train.strategy=ddp")
            blocks = fully_shard_policy(policy)
            if self.dist.is_main:
                print(f"[crl.train] fsdp: {blocks} transformer blocks and the policy's root sharded over {self.dist.world_size} "
                      "processes", flush=True)
        self.loss = (loss if loss is not None else ChunkBCLoss(policy)).to(self.device)
        self.step_loss = self.loss  # what train_step calls: the loss itself, or its DDP wrapper
        if self.dist.enabled and not self.fsdp:
            from torch.nn.parallel import DistributedDataParallel

            # broadcasts rank 0's weights at construction; all-reduces (averages) gradients in backward
            self.step_loss = DistributedDataParallel(self.loss, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        groups = parameter_groups(policy.model, lr=cfg.lr, weight_decay=cfg.weight_decay, backbone_lr=cfg.backbone_lr)
        self.optimizer = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = paper_schedule(self.optimizer, cfg)
        self.buffer = buffer if buffer is not None else ReplayBuffer(
            storage=TensorStorage(dataset.data), sampler=self._demo_sampler(dataset), batch_size=cfg.batch_size
        )
        # the first-steps oversampling ends at cfg.first_steps_until (the demo buffer's only: a given buffer keeps its sampler)
        self._weighted_until = cfg.first_steps_until if buffer is None and cfg.first_steps_share else None
        if self._weighted_until == FIRST_STEPS_UNTIL_WORDS and len(set(dataset.instructions)) < 2:
            raise ValueError(f"train.first_steps_until={FIRST_STEPS_UNTIL_WORDS!r} ends the first-steps share once the policy uses "
                             f"the words, which rows of one instruction ({dataset.instructions[0]!r}) cannot show: give a step, "
                             "or train on a multi-instruction suite (env=ColorSuite)")
        self.ema = None
        if cfg.ema_decay:
            if self.fsdp:
                raise ValueError("train.ema_decay needs the whole policy in each process; under train.strategy=fsdp set train.ema_decay=0")
            from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

            # buffers too: the normalisation statistics travel with the averaged weights
            self.ema = AveragedModel(policy.model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)
        self.checkpoint_extras = None
        self.step = 0
        self.history: list[dict] = []
        self._grad_norms: list[float] = []  # each step's global norm before clipping, since the last log row
        self._module_grad_norms: dict[str, float] = {}  # per module, at the step of a log row
        self._instruction_effect: float | None = None  # at the step of a log row (instruction_effect)
        self._state_effects: dict[str, float] = {}  # likewise, per proprio entry (state_effects)
        self.generator = torch.Generator().manual_seed(seed)

    def _demo_sampler(self, dataset: DemoDataset, share: float | None = None):
        """Uniform over the demo rows, or (``first_steps_share``, or ``share``) the rows of each demo's first
        steps drawn with that share: where only the instruction says which way to go (the colour suite)."""
        share = self.cfg.first_steps_share if share is None else share
        if not share:
            return RandomSampler()
        if "step" not in dataset.data.keys():
            raise ValueError("train.first_steps_share needs each row's step in its demo (the demo caches' 'step'); these rows have none")
        return WeightedSampler(first_steps_weights(dataset.data["step"], self.cfg.first_steps, share))

    def _end_first_steps_share(self) -> None:
        """From here on draw with ``train.first_steps_after`` (0: uniformly, TorchRL's ``RandomSampler``)."""
        self.buffer.set_sampler(self._demo_sampler(self.dataset, share=self.cfg.first_steps_after))
        self._weighted_until = None

    def recent_instruction_effect(self) -> float | None:
        """The mean ``instruction_effect`` of the last 5 log rows that measured one (``None``: none did)."""
        effects = [row["instruction_effect"] for row in self.history if "instruction_effect" in row][-INSTRUCTION_CHECK_ROWS:]
        return sum(effects) / len(effects) if effects else None

    def _words_in_use(self) -> bool:
        """``first_steps_until=instruction``: rank 0's verdict for every rank, at a log row: the recent
        ``instruction_effect`` at ``train.instruction_check_min``."""
        effect = self.recent_instruction_effect() if self.dist.is_main else None
        return self.dist.mean(float(effect is not None and effect >= self.cfg.instruction_check_min)) > 0

    # -- checkpoints ------------------------------------------------------------------------------

    @property
    def last_checkpoint(self) -> Path:
        return self.run_dir / LAST

    def save_checkpoint(self) -> Path | None:
        """Write ``last/`` atomically; returns it. Under ``fsdp`` a collective (every rank calls
        it; rank 0 writes the gathered full state, or with ``checkpoint_format=sharded`` every rank
        writes its shards; the others get ``None``)."""
        if self.sharded:
            return self._save_sharded_checkpoint()
        # keyed by parameter index (one process, ddp) or by parameter name (fsdp's gathered full state)
        weights, optimizer_state = full_state_dicts(self.policy.model, self.optimizer) if self.fsdp else (None, self.optimizer.state_dict())
        if not self.dist.is_main:
            return None
        staging = Path(tempfile.mkdtemp(prefix=".ckpt-", dir=self.run_dir))
        if self.ema is not None:  # the published policy is the average; training resumes from the iterate
            weights = self.ema.module.state_dict()
        self.policy.model.save_pretrained(staging / "policy", state_dict=weights)
        self._write_trainer_state(staging, optimizer_state, "names" if self.fsdp else "indices")
        return replace_directory(staging, self.last_checkpoint)

    def _save_sharded_checkpoint(self) -> Path | None:
        """``checkpoint_format=sharded``: rank 0 makes the staging directory and writes what is not
        sharded (config, tokenizers, ``trainer.pt`` without the optimizer); every rank writes its shards
        of the weights (``policy/model.dcp``) and of the optimizer state (``optimizer.dcp``) into it;
        rank 0 renames it into place once all have written."""
        import torch.distributed as dist

        staging = [str(Path(tempfile.mkdtemp(prefix=".ckpt-", dir=self.run_dir)))] if self.dist.is_main else [None]
        dist.broadcast_object_list(staging, src=0)
        staging = Path(staging[0])
        if self.dist.is_main:
            self.policy.model.save_pretrained(staging / "policy", weights=False)
        self.dist.barrier()
        save_sharded(self.policy.model, self.optimizer, staging / "policy" / SHARDED_WEIGHTS_DIR, staging / SHARDED_OPTIMIZER_DIR)
        self.dist.barrier()  # every rank's shards are on disk
        if not self.dist.is_main:
            return None
        self._write_trainer_state(staging, None, "sharded")
        return replace_directory(staging, self.last_checkpoint)

    def _write_trainer_state(self, staging: Path, optimizer_state: dict | None, optimizer_format: str) -> None:
        torch.save(
            {
                "step": self.step,
                **({"iterate": self.policy.model.state_dict(), "ema_updates": self.ema.n_averaged} if self.ema is not None else {}),
                "optimizer": optimizer_state,
                "optimizer_format": optimizer_format,  # indices, names (fsdp, gathered) or sharded (optimizer.dcp/)
                "optimizer_groups": len(self.optimizer.param_groups),
                "scheduler": self.scheduler.state_dict(),
                "history": self.history,
                "config": asdict(self.cfg),
                "task": self.task,
                "tasks": list(self.tasks) if self.tasks is not None else None,
                "rng": {"torch": torch.get_rng_state(), "python": random.getstate(), "sampler": self.generator.get_state()},
            },
            staging / TRAINER_STATE,
        )
        if self.checkpoint_extras is not None:
            self.checkpoint_extras(staging)

    def recover_checkpoint(self) -> None:
        """Rank 0 completes a save cut off between its two renames and removes saves cut off
        before them; every rank waits, so that all read the same checkpoint afterwards."""
        if self.dist.is_main:
            recover_directory(self.last_checkpoint)
            for staging in self.run_dir.glob(".ckpt-*"):  # incomplete
                shutil.rmtree(staging, ignore_errors=True)
        self.dist.barrier()

    def maybe_resume(self) -> bool:
        """Load the last checkpoint of this run directory, if any. True when resumed."""
        self.recover_checkpoint()
        if not (self.last_checkpoint / TRAINER_STATE).is_file():
            return False
        state = load_trainer_state(self.last_checkpoint / TRAINER_STATE)
        saved_format = state.get("optimizer_format", "indices")
        # a sharded checkpoint's weights are read into this run's shards below, never whole into each rank
        loaded = CompressorVLA.from_pretrained(self.last_checkpoint / "policy", load_weights=saved_format != "sharded")
        differences = self.policy.config.differences(loaded.config)
        if differences:
            raise ValueError(f"{self.last_checkpoint} holds a different policy than this run builds ({'; '.join(differences)}): "
                             "resume with the settings it was trained with, or use another checkpoint_dir")
        if state.get("task", self.task) != self.task:
            raise ValueError(f"{self.last_checkpoint} is a checkpoint of task {state['task']}, not {self.task}: use another checkpoint_dir")
        if state.get("tasks") and self.tasks is not None and tuple(state["tasks"]) != self.tasks:
            raise ValueError(f"{self.last_checkpoint} was trained on {self.task}'s tasks {state['tasks']}, not {list(self.tasks)} "
                             "(env.tasks): use another checkpoint_dir")
        format_ = ("sharded" if self.sharded else "names") if self.fsdp else "indices"
        if saved_format != format_:
            written = {"names": "under train.strategy=fsdp", "sharded": "under train.strategy=fsdp as shards (train.checkpoint_format=sharded)",
                       "indices": "without fsdp"}[saved_format]
            wanted = {"names": "shards the policy and writes full checkpoints", "indices": "does not shard",
                      "sharded": "writes sharded checkpoints"}[format_]
            raise ValueError(f"{self.last_checkpoint} was written {written} and this run {wanted} (fsdp shards only under "
                             "torchrun with 2 or more processes; train.checkpoint_format): resume it the way it was written, "
                             "or start another checkpoint_dir from its policy (init=)")
        if (self.ema is not None) != ("iterate" in state):
            raise ValueError(f"{self.last_checkpoint} was trained {'with' if 'iterate' in state else 'without'} a moving average of its "
                             f"weights and this run has train.ema_decay={self.cfg.ema_decay}: resume it with the setting it was "
                             "trained with, or start another checkpoint_dir from its policy (init=)")
        if self.ema is not None:
            self.ema.module.load_state_dict(loaded.state_dict())
            self.ema.n_averaged.copy_(state["ema_updates"])
            self.policy.model.load_state_dict(state["iterate"])
        elif not self.fsdp:
            self.policy.model.load_state_dict(loaded.state_dict())  # into this run's tensors, on its device
        # the vocabulary the weights were trained with, whatever the default tokenizer is today
        for model in (self.policy.model, *((self.ema.module,) if self.ema is not None else ())):
            model.tokenizer, model.instructions = loaded.tokenizer, loaded.instructions
        saved_groups = state.get("optimizer_groups") or len(state["optimizer"]["param_groups"])
        groups = len(self.optimizer.param_groups)
        if saved_groups != groups:
            raise ValueError(f"{self.last_checkpoint} holds an optimizer with {saved_groups} parameter group(s); this run has {groups} "
                             "(no weight decay on biases, norms, queries and FiLM; optim.backbone_lr): resume it with the crl "
                             "version that wrote it, or start another checkpoint_dir from its policy")
        if self.sharded:  # each rank reads the parts of its own shards, whatever the number of ranks that wrote them
            load_sharded(self.policy.model, self.optimizer, self.last_checkpoint / "policy" / SHARDED_WEIGHTS_DIR,
                         self.last_checkpoint / SHARDED_OPTIMIZER_DIR)
        elif self.fsdp:  # each rank keeps its shard of the full weights and moments
            load_full_state_dicts(self.policy.model, self.optimizer, loaded.state_dict(), state["optimizer"])
        else:
            self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.history = state["step"], state["history"]
        if self._weighted_until == FIRST_STEPS_UNTIL_WORDS and any("first_steps_share" in row for row in self.history):
            self._end_first_steps_share()  # the run had switched (first_steps_until=instruction) before this checkpoint
        torch.set_rng_state(state["rng"]["torch"])
        random.setstate(state["rng"]["python"])
        self.generator.set_state(state["rng"]["sampler"])
        print(f"[crl.train] resumed {self.last_checkpoint} at step {self.step}", flush=True)
        return True

    # -- the loop ---------------------------------------------------------------------------------

    def train_step(self) -> float:
        """One optimizer step on one global batch; returns its loss (averaged over ranks)."""
        if isinstance(self._weighted_until, int) and self.step >= self._weighted_until:  # also right after a resume past it
            self._end_first_steps_share()
        batch = self.buffer.sample()
        if keys.INSTRUCTION_ID_KEY in batch.keys():  # each row its own instruction
            texts = self.dataset.instruction_texts(batch.get(keys.INSTRUCTION_ID_KEY))
            batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(texts))
        else:  # a buffer of rows without ids (e.g. a user's own): the dataset's instruction
            batch.set_non_tensor(keys.INSTRUCTION_KEY, self.dataset.instruction)
        if self.augment is not None and self.step >= self.cfg.recolour_from:  # frames and words, before the shift
            batch = self.augment(batch, self.generator)
        for camera in self.policy.config.cameras:
            key = (*keys.IMAGE_KEY, camera)
            if key in batch.keys(True):  # rows of visual tokens have no frames to shift
                batch.set(key, random_shift(batch.get(key), self.cfg.random_shift, self.generator))
        batch = self.dist.shard(batch).to(self.device, non_blocking=True)
        with autocast(self.device, self.cfg.precision):
            losses = self.step_loss(batch)
            loss = sum(value for name, value in losses.items() if name.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)  # the norm before clipping
        self._grad_norms.append(float(norm.full_tensor() if hasattr(norm, "full_tensor") else norm))  # fsdp: a DTensor
        if (self.step + 1) % self.cfg.log_every == 0:  # measured for rank 0's log row
            if self.dist.is_main and not self.fsdp:  # a shard's norm is not its module's
                self._module_grad_norms = module_grad_norms(self.policy.model)
            if self.dist.is_main or self.fsdp:  # under fsdp every rank joins the forward's gathers
                self._instruction_effect = instruction_effect(self.policy, batch)
                self._state_effects = state_effects(self.policy, batch, self.dataset.meta.get("state_columns") or {})
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.policy.model)
        self.step += 1
        return self.dist.mean(loss.item())

    def check_instruction_use(self, bar: tqdm) -> bool | None:
        """``train.instruction_check_at``: is the policy using the words yet? The mean ``instruction_effect``
        of the last 5 log rows against ``train.instruction_check_min``; a warning when not, and the
        verdict logged as ``instruction_check`` (1 passed, 0 not). ``None`` where no row measured one."""
        mean = self.recent_instruction_effect()
        if mean is None:
            return None
        passed = mean >= self.cfg.instruction_check_min
        self.log({"step": self.step, "instruction_check": float(passed)})
        if not passed:
            bar.write(f"[crl.train] warning: at step {self.step} the policy still ignores the instruction (instruction_effect "
                      f"{mean:.3f} over the last {INSTRUCTION_CHECK_ROWS} log rows, below train.instruction_check_min="
                      f"{self.cfg.instruction_check_min}): this run may be on the plateau where the words are never used "
                      "(README, session 42: seeds that never leave it, and compressor.query_norm=true with a larger "
                      "train.first_steps_share taking two of them off)")
        return passed

    def kept_policy_dir(self, step: int) -> Path:
        """Where ``train.keep_every`` keeps the policy of ``step``: ``<run_dir>/steps/step-<step>/``."""
        return self.run_dir / KEPT_DIR / f"step-{step}"

    def keep_policy(self) -> Path | None:
        """Write the policy evaluation would run (the moving average where there is one) to
        :meth:`kept_policy_dir`, atomically, for measuring a run along its way (a policy directory:
        ``from_pretrained``, ``rollout_eval.py checkpoint=...`` and the benchmarks read it). Under
        ``fsdp`` a collective; rank 0 writes."""
        policy = self.evaluation_policy()
        if policy is None:
            return None
        return policy.model.save_pretrained(self.kept_policy_dir(self.step))

    def evaluation_policy(self) -> CompressorVLAPolicy | None:
        """The policy evaluation runs: this one, its moving average (``cfg.ema_decay``), or under
        ``fsdp`` an unsharded copy on rank 0 (a collective: the full weights are gathered, written
        and read back; ``None`` elsewhere)."""
        if self.ema is not None:  # the moving average of the weights (cfg.ema_decay), on the trainer's device
            return CompressorVLAPolicy(self.ema.module).eval()
        if not self.fsdp:
            return self.policy
        weights, _ = full_state_dicts(self.policy.model)  # the weights only: the moments stay sharded
        if not self.dist.is_main:
            return None
        with tempfile.TemporaryDirectory(prefix=".eval-", dir=self.run_dir) as tmp:
            self.policy.model.save_pretrained(Path(tmp) / "policy", state_dict=weights)
            copy = CompressorVLAPolicy.from_pretrained(Path(tmp) / "policy")
        return copy.to(self.device)

    def evaluate(self, episodes: int, *, stop_on_success: bool, seed: int = EVAL_SEED_BASE,
                 policy: CompressorVLAPolicy | None = None) -> dict:
        policy = policy if policy is not None else self.policy
        if is_suite(self.task):  # every task of the suite, ``episodes`` each
            result = evaluate_suite(
                policy, self.tasks or self.task, episodes=episodes, seed=seed, replan_interval=self.cfg.replan_interval,
                stop_on_success=stop_on_success, exclude_seeds=self.dataset.seeds, env_kwargs=self.env_kwargs,
                num_envs=self.eval_processes,
            )
            return with_task_success(result)
        return evaluate(
            policy, self.task, episodes=episodes, seed=seed, replan_interval=self.cfg.replan_interval,
            stop_on_success=stop_on_success, exclude_seeds=self.dataset.seeds, env_kwargs=self.env_kwargs,
            num_envs=self.eval_processes,
        )

    def log(self, row: dict) -> None:
        self.history.append(row)
        if self.logger is not None:
            for name, value in row.items():
                if name != "step" and isinstance(value, (int, float)):
                    self.logger.log_scalar(name, value, step=row["step"])

    def run(self, *, save_at_end: bool = True) -> dict:
        """Train to ``cfg.steps`` (from the last checkpoint if there is one); returns a summary.

        ``save_at_end=False`` leaves the final checkpoint to the caller (who may save more with it)."""
        self.policy.train()
        if self.frozen is not None:
            self.frozen.eval()
        start_step = self.step
        losses, tick = [], time.perf_counter()
        main = self.dist.is_main  # the other ranks train only: no logs, evaluations or checkpoints
        with tqdm(total=self.cfg.steps, initial=self.step, desc="behaviour cloning", disable=not main) as bar:
            while self.step < self.cfg.steps:
                losses.append(self.train_step())
                bar.update(1)
                if main and self.step % self.cfg.log_every == 0:
                    elapsed = time.perf_counter() - tick
                    row = {"step": self.step, "loss_bc": sum(losses) / len(losses),
                           "lr": self.scheduler.get_last_lr()[0], "steps_per_s": len(losses) / elapsed,
                           "grad_norm": sum(self._grad_norms) / len(self._grad_norms),
                           **{f"grad_norm.{name}": value for name, value in self._module_grad_norms.items()}}
                    if self._instruction_effect is not None:
                        row["instruction_effect"] = self._instruction_effect
                    row.update({f"state_effect.{name}": value for name, value in self._state_effects.items()})
                    self.log(row)
                    self._grad_norms, self._module_grad_norms, self._state_effects = [], {}, {}
                    if self.cfg.instruction_check_at is not None and self.step - self.cfg.log_every < self.cfg.instruction_check_at <= self.step:
                        self.check_instruction_use(bar)
                    bar.set_postfix(loss=f"{row['loss_bc']:.4f}", **({"instr": f"{row['instruction_effect']:.3f}"}
                                                                     if "instruction_effect" in row else {}))
                    losses, tick = [], time.perf_counter()
                if self._weighted_until == FIRST_STEPS_UNTIL_WORDS and self.step % self.cfg.log_every == 0 and self._words_in_use():
                    if main:  # the switch in the history, for the curves and a resume (maybe_resume)
                        self.log({"step": self.step, "first_steps_share": self.cfg.first_steps_after})
                        bar.write(f"[crl.train] step {self.step}: the policy uses the words (instruction_effect "
                                  f"{self.recent_instruction_effect():.3f}); first-steps share {self.cfg.first_steps_share} -> "
                                  f"{self.cfg.first_steps_after} (train.first_steps_after)")
                    self._end_first_steps_share()
                evaluates = self.cfg.eval_episodes and (self.step % self.cfg.eval_every == 0 or self.step == self.cfg.steps)
                policy = self.evaluation_policy() if evaluates and (main or self.fsdp) else None  # fsdp: every rank gathers
                if main and evaluates:
                    result = self.evaluate(self.cfg.eval_episodes, stop_on_success=True, seed=self.cfg.eval_seed, policy=policy)
                    del policy  # fsdp: the unsharded copy, freed before training goes on
                    subgoals = {k: v for k, v in result["subgoal_rates"].items() if k != "success"}
                    self.log({"step": self.step, "eval_success": result["success_rate"],
                              **{f"eval_{k}": v for k, v in subgoals.items()}})
                    bar.write(f"[crl.train] step {self.step}: success {result['success_rate']:.0%} over {result['episodes']} "
                              f"validation episodes (seeds {min(result['seeds'])}..{max(result['seeds'])})"
                              + (f" (reached: {format_rates(subgoals)})" if subgoals else ""))
                    tick = time.perf_counter()
                if (main or self.fsdp) and (self.step % self.cfg.checkpoint_every == 0 or (save_at_end and self.step == self.cfg.steps)):
                    self.save_checkpoint()
                if self.cfg.keep_every and self.step % self.cfg.keep_every == 0 and (main or self.fsdp):
                    self.keep_policy()
        return {"start_step": start_step, "steps": self.step, "history": self.history}


def write_history_csv(history: list[dict], path: Path) -> None:
    """All logged rows in one CSV (columns: every key that appears)."""
    columns = sorted({k for row in history for k in row}, key=lambda k: (k != "step", k))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(history)


def plot_history(history: list[dict], path: Path) -> None:
    """The training curve: loss and evaluation success against steps, as a PNG (and the
    instruction effect, where the rows have several instructions, and each proprio entry's effect)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    train = [(r["step"], r["loss_bc"]) for r in history if "loss_bc" in r]
    if train:
        ax.plot(*zip(*train), label="L1 loss (normalised)", color="tab:blue")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    effect = [(r["step"], r["instruction_effect"]) for r in history if "instruction_effect" in r]
    if effect:
        ax.plot(*zip(*effect), label="instruction effect (chunk change, std units)", color="tab:orange")
    entries = sorted({k.removeprefix("state_effect.") for r in history for k in r if k.startswith("state_effect.")})
    for entry in entries:  # each proprio entry's effect (state_effects), dashed
        ax.plot(*zip(*[(r["step"], r[f"state_effect.{entry}"]) for r in history if f"state_effect.{entry}" in r]),
                "--", linewidth=1, label=f"{entry} effect")
    evals = [(r["step"], r["eval_success"]) for r in history if "eval_success" in r]
    if evals:
        ax2 = ax.twinx()
        ax2.plot(*zip(*evals), "o-", label="closed-loop success", color="tab:green")
        ax2.set_ylabel("success rate")
        ax2.set_ylim(-0.02, 1.02)
    if effect or entries:
        ax.set_ylabel("loss; input effects")
        ax.legend(loc="lower left", fontsize=8)
    ax.set_title("behaviour cloning")
    fig.tight_layout()
    save_figure(fig, path)

