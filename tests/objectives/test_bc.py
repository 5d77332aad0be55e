"""ChunkBCLoss: TorchRL's BCLoss on normalised chunks with the pad mask."""

import torch
from tensordict import TensorDict

from crl import keys
from crl.modules import CompressorVLAPolicy, PolicyConfig
from crl.objectives import ChunkBCLoss


def setup(n=4):
    torch.manual_seed(0)
    policy = CompressorVLAPolicy(PolicyConfig(action_dim=4, chunk_size=4, proprio_dim=5, compressor={"num_heads": 4})).eval()
    policy.model.set_normalization(action_mean=torch.tensor([0.0, 0.0, 0.0, 1.0]), action_std=torch.tensor([0.1, 0.1, 0.1, 2.0]))
    batch = TensorDict(
        {
            "observation": {"image": {"base_camera": torch.randint(0, 256, (n, 3, 64, 64), dtype=torch.uint8)}, "state": torch.randn(n, 5)},
            "language_instruction": "pick up the red cube and move it to the goal",
            "vla_action": {"chunk": torch.randn(n, 4, 4) * 0.1},
            "action_is_pad": torch.zeros(n, 4, dtype=torch.bool),
        },
        batch_size=[n],
    )
    return policy, batch


class TestChunkBCLoss:
    def test_l1_in_normalised_units(self):
        policy, batch = setup()
        loss = ChunkBCLoss(policy)(batch.clone())["loss_bc"]
        pred = policy(batch.clone())[keys.ACTION_CHUNK_NORMALIZED_KEY]
        expected = (pred - policy.model.normalise_actions(batch[keys.ACTION_CHUNK_KEY])).abs().mean()
        torch.testing.assert_close(loss, expected)

    def test_padded_steps_do_not_count(self):
        policy, batch = setup()
        batch[keys.ACTION_IS_PAD_KEY][:, 2:] = True
        base = ChunkBCLoss(policy)(batch.clone())["loss_bc"]
        wrong = batch.clone()
        wrong[keys.ACTION_CHUNK_KEY][:, 2:] = 1e3  # garbage only where padded
        torch.testing.assert_close(ChunkBCLoss(policy)(wrong)["loss_bc"], base)

    def test_gradients_reach_the_policy(self):
        policy, batch = setup()
        ChunkBCLoss(policy)(batch)["loss_bc"].backward()
        assert policy.model.action_head.net[-1].weight.grad.abs().sum() > 0
        assert policy.model.vision_tower.backbones[0].position.grad is not None

    def test_in_keys_name_the_demonstrated_chunk(self):
        policy, _ = setup()
        loss = ChunkBCLoss(policy)
        assert keys.ACTION_CHUNK_KEY in loss.in_keys and keys.ACTION_IS_PAD_KEY in loss.in_keys
        assert keys.ACTION_CHUNK_NORMALIZED_KEY not in loss.in_keys
