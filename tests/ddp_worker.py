"""One rank of the data-parallel loss-curve test (tests/test_distributed.py), started by torchrun.

    torchrun --nproc_per_node=N tests/ddp_worker.py CACHE OUT.json STEPS GLOBAL_BATCH
"""

import json
import sys
import tempfile

import torch

from crl import keys
from crl.data.dataset import load_demo_dataset
from crl.distributed import Distributed
from crl.envs import get_task
from crl.modules.factory import load_config_group, policy_from_config
from crl.trainer import BCTrainer, TrainConfig


def main(cache: str, out: str, steps: int, batch_size: int) -> None:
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
                      checkpoint_every=10_000, log_every=10_000)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = BCTrainer(policy, dataset, cfg, run_dir=run_dir, task="PickCube", dist=dist)
        losses = [trainer.train_step() for _ in range(steps)]
    if dist.is_main:
        weights = torch.cat([p.detach().flatten() for p in policy.parameters()])
        with open(out, "w") as f:
            json.dump({"losses": losses, "world_size": dist.world_size, "weight_sum": float(weights.double().sum()),
                       "weight_norm": float(weights.double().norm())}, f)
    dist.close()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
