"""The update step of the training loop: AdamW over parameter groups, the paper's schedule,
gradient clipping and an optional moving average of the weights, as one object with its state."""

from __future__ import annotations

import warnings

import torch

from crl.training.config import TrainConfig

__all__ = ["Updater", "adamw", "paper_schedule", "parameter_groups", "NO_DECAY", "BACKBONES"]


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


FUSED_DEVICES = ("cpu", "cuda")  # where crl trains (crl.distributed.resolve_device) and torch has the fused AdamW kernel


def adamw(groups: list[dict], *, lr: float, weight_decay: float, fused: bool = True) -> torch.optim.AdamW:
    """AdamW over ``groups`` (``optimizer.defaults["fused"]`` says which kernel). ``fused``: one kernel over every tensor where this
    build of torch has it for these parameters (the CPU default's 89 tensors: 4.5 ms a step against 24-32 ms for the
    per-tensor loop, measured beside a training run, commit 0665ffe; ``benchmarks/train_step.py --no-fused`` measures
    both); sharded (FSDP's DTensor) parameters take the loop, and parameters the fused kernel refuses (a complex
    dtype, another device) take it with one warning."""
    params = [p for group in groups for p in group["params"]]
    if fused and any(type(p).__name__ == "DTensor" for p in params):
        fused = False
    refused = [f"{p.dtype} on {p.device.type}" for p in params if not p.is_floating_point() or p.device.type not in FUSED_DEVICES]
    if fused and refused:  # torch checks at the first step, not here: an error there would be mid-run
        warnings.warn(f"optim.fused=true: fused AdamW takes floating-point parameters on {FUSED_DEVICES}, not {sorted(set(refused))}; "
                      "using the per-tensor AdamW", stacklevel=2)
        fused = False
    if fused:
        return torch.optim.AdamW(groups, lr=lr, weight_decay=weight_decay, fused=True)
    return torch.optim.AdamW(groups, lr=lr, weight_decay=weight_decay)


class Updater:
    """Owns the optimizer, its schedule, the clipping and the moving average of ``model``'s weights.

    The loop calls :meth:`backward` (gradients, clipped; returns the norm before clipping), lets its
    callbacks read the gradients, then :meth:`apply` (optimizer and schedule step, the average
    updated): TorchRL's ``OptimizationStepper`` split where diagnostics need the gradients.

    With ``cfg.ema_decay > 0`` it keeps an exponential moving average of the weights
    (``torch.optim.swa_utils.AveragedModel``, buffers included so the normalisation statistics travel
    with it, as diffusion policy and LeRobot do).

    Example:
        >>> updater = Updater(policy.model, TrainConfig(lr=5e-4))
        >>> norm = updater.backward(loss); updater.apply()
    """

    def __init__(self, model: torch.nn.Module, cfg: TrainConfig):
        self.model, self.cfg = model, cfg
        groups = parameter_groups(model, lr=cfg.lr, weight_decay=cfg.weight_decay, backbone_lr=cfg.backbone_lr)
        self.optimizer = adamw(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=cfg.fused)
        self.scheduler = paper_schedule(self.optimizer, cfg)
        self.ema = None
        if cfg.ema_decay:
            from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

            self.ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True)

    @property
    def fused(self) -> bool:
        """Whether the optimizer steps with the fused kernel: as built, or as a resumed state's groups were saved
        (torch's ``load_state_dict`` keeps the saved groups' setting)."""
        return bool(self.optimizer.param_groups[0].get("fused"))

    @property
    def lr(self) -> float:
        return self.scheduler.get_last_lr()[0]

    def backward(self, loss: torch.Tensor) -> torch.Tensor:
        """Zero the gradients, back-propagate ``loss``, clip; returns the global norm before clipping."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        return torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)

    def apply(self) -> None:
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
