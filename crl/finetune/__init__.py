"""RL fine-tuning from task reward: a residual actor-critic on a frozen Compressor-VLA.

- :mod:`crl.finetune.env`: the frozen policy inside the env (:class:`FrozenBasePolicy`), its features,
  the simulator state for the critic, the residual action mapping and the reward;
- :mod:`crl.finetune.agent`: the residual actor (TorchRL ``ProbabilisticActor``) and its SAC learner;
- :mod:`crl.finetune.run`: the phase on the training loop: replay of features, collection, warm-up,
  target updates, evaluation, checkpoints with the buffer;
- :mod:`crl.finetune.job`: ``scripts/finetune.py``'s job.
"""

from crl.finetune.agent import ResidualAgent, ResidualConfig, ResidualPolicy
from crl.finetune.env import FrozenBasePolicy, residual_env, residual_env_factory
from crl.finetune.run import FinetuneConfig, ResidualReplay, evaluate_residual, residual_trainer

__all__ = ["ResidualAgent", "ResidualConfig", "ResidualPolicy", "FrozenBasePolicy", "residual_env", "residual_env_factory",
           "FinetuneConfig", "ResidualReplay", "evaluate_residual", "residual_trainer"]
