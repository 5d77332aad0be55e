"""The policy inside TorchRL's own pipeline: a crl env, MultiStepActorWrapper, a Collector, a replay buffer, BCLoss."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import BCLoss

from crl import keys
from crl.envs import get_task, make_env
from crl.modules import make_closed_loop_actor, with_init_tracker
from crl.modules.factory import load_config_group, policy_from_config


@pytest.fixture(scope="module")
def env():
    env = with_init_tracker(make_env("PickCube", image_size=64))
    yield env
    env.close()


@pytest.fixture(scope="module")
def policy(env):
    torch.manual_seed(0)
    return policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), env=env).eval()


class TestClosedLoopActor:
    def test_policy_is_sized_by_the_env(self, policy):
        assert (policy.config.action_dim, policy.config.proprio_dim, policy.config.cameras) == (4, 20, ["base_camera"])
        # the camera views it is trained on travel with it, so evaluation renders the same pictures
        assert policy.config.camera_views == get_task("PickCube").camera_views != {}
        assert policy.config.proprio == ["qpos", "is_grasped", "tcp_pose", "goal_pos"]  # and so does its state layout

    @pytest.mark.parametrize("replan", [2, 8])
    def test_executes_chunks_and_replans(self, env, policy, replan):
        calls = []
        handle = policy.encoder.register_forward_hook(lambda *args: calls.append(1))
        try:
            actor = make_closed_loop_actor(policy, replan_interval=replan)
            with torch.no_grad():
                td = env.rollout(8, actor, break_when_any_done=False)
        finally:
            handle.remove()
        assert td[keys.ACTION_KEY].shape == (8, 4)
        assert len(calls) == 8 // replan  # the policy runs once per re-plan, not once per step

    def test_bad_replan_interval(self, policy):
        with pytest.raises(ValueError, match=r"replan_interval=9 must be in \[1, chunk_size=8\]"):
            make_closed_loop_actor(policy, replan_interval=9)

    def test_wrong_image_size_is_named(self):
        env = make_env("PickCube", image_size=32)
        try:
            with pytest.raises(ValueError, match=r"renders \[\(32, 32\)\] images; the model's vision.image_size=64"):
                policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), env=env)
        finally:
            env.close()


class TestTorchRLPipeline:
    def test_collector_buffer_and_bc_loss(self, env, policy):
        """The README example: collect with the actor, store compressed tokens, train the decoder on them."""
        actor = make_closed_loop_actor(policy, replan_interval=4)
        collector = Collector(env, actor, frames_per_batch=8, total_frames=16)
        buffer = ReplayBuffer(storage=LazyTensorStorage(100))
        for batch in collector:
            with torch.no_grad():  # store compressed tokens instead of frames: 32x128 floats, not 3x64x64 bytes
                batch = policy.encoder(batch.exclude("next").reshape(-1)).exclude(keys.IMAGE_KEY)
            buffer.extend(batch)
        collector.shutdown()
        assert len(buffer) == 16
        sample = buffer.sample(4)
        assert sample[keys.VISUAL_TOKENS_KEY].shape == (4, 32, 128)
        assert keys.IMAGE_KEY not in sample.keys(True)

        sample[keys.ACTION_CHUNK_NORMALIZED_KEY] = torch.zeros(4, 8, 4)  # targets (issue 4 builds real ones)
        sample["action_is_pad"] = torch.zeros(4, 8, dtype=torch.bool)
        policy.train()
        loss = BCLoss(policy.decoder, loss_function="l1")
        loss.set_keys(action=keys.ACTION_CHUNK_NORMALIZED_KEY, pad_mask="action_is_pad")
        loss(sample)["loss_bc"].backward()
        assert policy.model.action_head.net[1].weight.grad is not None
        assert policy.model.vision_tower.backbones[0].position.grad is None  # decoder-only: vision untouched
        policy.eval()
