"""The residual actor-critic that fine-tunes a frozen Compressor-VLA from reward.

- :class:`ResidualConfig`: sizes, the bound ``alpha`` and the SAC settings, saved with the weights;
- :class:`ResidualAgent`: the actor (a TorchRL ``ProbabilisticActor``, Tanh-normal on ``[-1, 1]^A``,
  its last layer zero-initialised so that its deterministic output is 0: fine-tuning starts exactly at
  the BC policy) and TorchRL's ``SACLoss`` over an ensemble of LayerNorm MLP critics, which reads the
  privileged simulator state besides the actor's input (asymmetric actor-critic). The loss holds the
  critics, their targets and the entropy coefficient, so the agent's ``state_dict`` is the whole learner;
- :class:`ResidualPolicy`: the actor as the module a :class:`~crl.training.Trainer` trains and
  publishes (``.model`` is the agent, as :class:`~crl.modules.CompressorVLAPolicy`'s is the network).

What the actor reads and how its output reaches the simulator is the env's business
(:class:`crl.finetune.env.FrozenBasePolicy`): one flat ``("residual", "observation")`` vector (the frozen
VLA's features for the current chunk, proprio, the base action, the step's index in the chunk), and its
action ``r`` becomes ``base + alpha * r`` (in units of the action bounds' half-range).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, ValueEstimators

from crl.io import staged_directory

__all__ = ["ResidualConfig", "ResidualAgent", "ResidualPolicy", "critic_values", "mlp", "OBSERVATION_KEY", "PRIVILEGED_KEY", "BASE_ACTION_KEY",
           "CONFIG_FILE", "WEIGHTS_FILE", "BASE_DIR"]

OBSERVATION_KEY = ("residual", "observation")  # what the actor reads (and the critic beside the privileged state)
PRIVILEGED_KEY = ("residual", "privileged")  # the simulator's state, for the critic alone
BASE_ACTION_KEY = ("residual", "base_action")  # the frozen policy's action for this step, env units
CONFIG_FILE, WEIGHTS_FILE, BASE_DIR = "residual_config.json", "residual.safetensors", "base"


@dataclass
class ResidualConfig:
    """The residual learner; ``finetune.*`` in ``configs/finetune.yaml`` sets the trainable half.

    The sizes (``observation_dim``, ``privileged_dim``, ``action_dim``) come from the env
    (:func:`crl.finetune.env.residual_sizes`); ``privileged`` names the simulator entries the critic reads,
    ``replan_interval`` the base policy's re-planning: both define the rows, so a resume must match them.
    """

    observation_dim: int
    action_dim: int
    privileged_dim: int = 0
    alpha: float = 0.25  # the residual's bound, in units of each action dimension's half-range
    hidden: int = 256
    layers: int = 2
    critics: int = 2  # Q-functions in the ensemble (SACLoss takes their minimum)
    init_std: float = 0.05  # the pre-tanh standard deviation at initialisation (exploration at step 0)
    learn_std: bool = True  # False: the standard deviation stays init_std (the actor learns its mean alone); True here
    # because checkpoints written before the setting existed learnt it (finetune.learn_std sets it for new runs)
    gamma: float = 0.97
    entropy_init: float = 0.05  # SAC's temperature at the start (learnt towards -action_dim entropy); with learn_std
    # false it stays there: a fixed scale of 0.05 has ~-1.6 entropy per dimension (log 0.05 + 1.42, less after the Tanh),
    # below that target's -1, so a learnt temperature grows without bound (0.001 -> 0.037 in 12,000 updates on StackCube:
    # docs/experiments/2026-12-25-residual-finetune.md)
    replan_interval: int | None = None  # the base policy's re-plan interval (the env's dynamics for the residual)
    privileged: list[str] = field(default_factory=list)  # the simulator entries the critic reads
    base: str = ""  # provenance: where the frozen policy came from (a copy is saved beside the weights)

    PROVENANCE = ("base",)

    def __post_init__(self):
        if not self.alpha > 0:
            raise ValueError(f"finetune.alpha={self.alpha} must be > 0: the residual's bound (a fraction of each action's "
                             "half-range; 0 would leave the base policy unchanged)")
        for name in ("observation_dim", "action_dim", "hidden", "layers", "critics"):
            if getattr(self, name) < 1:
                raise ValueError(f"ResidualConfig.{name}={getattr(self, name)} must be >= 1")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"finetune.gamma={self.gamma} must be in (0, 1)")
        if not self.init_std > 0 or not self.entropy_init > 0:
            raise ValueError(f"finetune.init_std={self.init_std} and finetune.entropy_init={self.entropy_init} must be > 0")

    def differences(self, other: ResidualConfig) -> list[str]:
        """The settings in which two residual learners differ (provenance aside), as ``"hidden: 256 != 128"``."""
        return [f"{f.name}: {getattr(self, f.name)} != {getattr(other, f.name)}" for f in fields(self)
                if f.name not in self.PROVENANCE and getattr(self, f.name) != getattr(other, f.name)]


def mlp(in_dim: int, out_dim: int, hidden: int, layers: int, *, layer_norm: bool) -> nn.Sequential:
    """``layers`` hidden Linear (+ LayerNorm) + ReLU blocks, then a Linear to ``out_dim``."""
    parts, width = [], in_dim
    for _ in range(layers):
        parts += [nn.Linear(width, hidden), *([nn.LayerNorm(hidden)] if layer_norm else []), nn.ReLU()]
        width = hidden
    return nn.Sequential(*parts, nn.Linear(width, out_dim))


class _Concat(nn.Module):
    """The critic: ``mlp(cat(observation, privileged, action))``."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))


class FixedScale(nn.Module):
    """``loc -> (loc, std)``: a Normal's parameters with a constant standard deviation (``learn_std=False``)."""

    def __init__(self, std: float):
        super().__init__()
        self.std = std

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return loc, torch.full_like(loc, self.std)


def critic_values(loss: SACLoss, rows: TensorDictBase) -> torch.Tensor:
    """``min_i Q_i(s, a)`` of each of ``rows`` (their own action) by ``loss``'s critics (not the target ones)."""
    inputs = rows.select(*loss.qvalue_network.in_keys)
    values = []
    for params in loss.qvalue_network_params.unbind(0):
        with params.to_module(loss.qvalue_network):
            values.append(loss.qvalue_network(inputs.copy()).get("state_action_value").squeeze(-1))
    return torch.stack(values).min(0).values


class ResidualAgent(nn.Module):
    """The residual actor and its SAC learner (see the module docstring).

    Example:
        >>> agent = ResidualAgent(ResidualConfig(observation_dim=290, action_dim=4, privileged_dim=60))
        >>> losses = agent.loss(batch)  # loss_actor, loss_qvalue, loss_alpha (TorchRL's SACLoss)
    """

    def __init__(self, config: ResidualConfig):
        super().__init__()
        self.config = config
        A = config.action_dim
        net = mlp(config.observation_dim, (2 if config.learn_std else 1) * A, config.hidden, config.layers, layer_norm=True)
        nn.init.zeros_(net[-1].weight)  # mean 0 (tanh(0) = 0: the base action) and std init_std at step 0
        nn.init.zeros_(net[-1].bias)
        scale = NormalParamExtractor(scale_mapping=f"biased_softplus_{config.init_std}") if config.learn_std else FixedScale(config.init_std)
        params = nn.Sequential(net, scale)
        spec = Bounded(-torch.ones(A), torch.ones(A), shape=(A,))
        self.actor = ProbabilisticActor(
            TensorDictModule(params, in_keys=[OBSERVATION_KEY], out_keys=["loc", "scale"]), in_keys=["loc", "scale"],
            spec=spec, distribution_class=TanhNormal, distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=False)
        critic_in = config.observation_dim + config.privileged_dim + A
        critic_keys = [OBSERVATION_KEY] + ([PRIVILEGED_KEY] if config.privileged_dim else []) + ["action"]
        critics = [ValueOperator(_Concat(mlp(critic_in, 1, config.hidden, config.layers, layer_norm=True)), in_keys=critic_keys)
                   for _ in range(config.critics)]
        self.loss = SACLoss(actor_network=self.actor, qvalue_network=critics, num_qvalue_nets=config.critics,
                            alpha_init=config.entropy_init, fixed_alpha=not config.learn_std, delay_qvalue=True,
                            target_entropy="auto", action_spec=spec)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
        _ = self.loss.target_entropy  # registers the buffer SACLoss creates on first use, so every agent's state_dict has it

    # -- persistence ------------------------------------------------------------------------------

    def save_pretrained(self, directory: str | os.PathLike, *, state_dict: dict | None = None, base: str | os.PathLike | None = None) -> Path:
        """Write ``residual_config.json`` and ``residual.safetensors`` (the whole learner) atomically into
        ``directory``, with a copy of the frozen policy (``base``: its directory, default ``config.base``)
        as ``base/``, so the directory loads alone (:func:`crl.finetune.load_finetuned`)."""
        from safetensors.torch import save_file

        source = base if base is not None else self.config.base
        source = Path(source) if source else None  # "" (no frozen policy named) is not the working directory
        with staged_directory(directory) as staging:
            (staging / CONFIG_FILE).write_text(json.dumps(asdict(self.config), indent=2))
            weights = state_dict if state_dict is not None else self.state_dict()
            # clones: the loss's parameter views share storage with the actor's, which safetensors refuses
            save_file({k: v.detach().clone().contiguous() for k, v in weights.items()}, str(staging / WEIGHTS_FILE))
            if source is not None and source.is_dir():
                shutil.copytree(source, staging / BASE_DIR)
        return Path(directory)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, **_) -> ResidualAgent:
        from safetensors.torch import load_file

        directory = Path(directory)
        if not (directory / CONFIG_FILE).is_file():
            raise FileNotFoundError(f"no residual fine-tuning checkpoint at {directory} (expected {CONFIG_FILE} there)")
        config = ResidualConfig(**json.loads((directory / CONFIG_FILE).read_text()))
        agent = cls(config)
        agent.load_state_dict(load_file(str(directory / WEIGHTS_FILE)))
        return agent

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device


class ResidualPolicy(TensorDictModuleBase):
    """The residual actor as a TensorDict module (reads ``("residual", "observation")``, writes ``action``
    in ``[-1, 1]^A``), with ``.model``, the :class:`ResidualAgent` that trains and checkpoints."""

    def __init__(self, agent: ResidualAgent):
        super().__init__()
        self.model = agent
        self.in_keys, self.out_keys = agent.actor.in_keys, agent.actor.out_keys

    @property
    def config(self) -> ResidualConfig:
        return self.model.config

    def forward(self, tensordict):
        return self.model.actor(tensordict)
