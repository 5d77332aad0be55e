"""One rank of the data-parallel loss-curve test (tests/test_distributed.py), started by torchrun.

    torchrun --nproc_per_node=N tests/ddp_worker.py CACHE OUT.json STEPS GLOBAL_BATCH [ddp|fsdp]
"""

import json
import sys
import tempfile

import torch

from crl import keys
from crl.data.dataset import load_demo_dataset
from crl.distributed import Distributed, full_state_dicts
from crl.envs import get_task
from crl.modules.factory import load_config_group, policy_from_config
from crl.training import TrainConfig, behaviour_cloning_trainer


def main(cache: str, out: str, steps: int, batch_size: int, strategy: str = "ddp") -> None:
    torch.set_num_threads(1)
    dist = Distributed.from_environment("cpu")
    torch.manual_seed(0)  # every rank builds the same weights (DDP also broadcasts rank 0's)
    dataset = load_demo_dataset(cache, chunk_size=8, proprio=get_task("PickCube").proprio)
    # rows without padded steps: BCLoss averages over unpadded steps, so with padding the mean of the
    # two halves' means would differ from the whole batch's mean by the halves' padding counts
    dataset.data = dataset.data[~dataset.data[keys.ACTION_IS_PAD_KEY].any(-1)]
    policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4,
                                proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], proprio=dataset.meta["proprio"])
    cfg = TrainConfig(steps=steps, batch_size=batch_size, warmup_steps=2, random_shift=4, lr=1e-3, eval_episodes=0,
                      checkpoint_every=10_000, log_every=10_000, strategy=strategy)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = behaviour_cloning_trainer(policy, dataset, cfg, run_dir=run_dir, task="PickCube", dist=dist)
        losses = [trainer.train_step()["loss_bc"] for _ in range(steps)]
        # the full weights (gathered from the shards under fsdp), in parameter order
        full = full_state_dicts(policy.model, trainer.optimizer)[0] if trainer.fsdp else None
    if dist.is_main:
        names = [name for name, _ in policy.model.named_parameters()]
        params = [full[name] for name in names] if full is not None else list(policy.model.parameters())
        weights = torch.cat([p.detach().flatten() for p in params])
        with open(out, "w") as f:
            json.dump({"losses": losses, "world_size": dist.world_size, "sharded": trainer.fsdp, "weight_sum": float(weights.double().sum()),
                       "weight_norm": float(weights.double().norm())}, f)
    dist.close()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), *sys.argv[5:])
