"""The policy inside TorchRL's own pipeline: a crl env, MultiStepActorWrapper, a Collector, a replay buffer, BCLoss."""

from pathlib import Path

import pytest
import torch

from crl import keys
from crl.envs import get_task, make_env
from crl.modules import make_closed_loop_actor, with_init_tracker
from crl.modules.factory import load_config_group, policy_from_config
from crl.objectives import ChunkBCLoss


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

    def test_actions_are_the_chunk_in_order_and_a_reset_starts_a_new_chunk(self, policy):
        """Whole chunks (replan 8) in 3-step episodes: steps 0-2 are chunk A's first three actions, the
        reset at step 3 discards the rest of A, and steps 3-5 are chunk B's first three."""
        chunks = []
        handle = policy.decoder.register_forward_hook(lambda module, args, out: chunks.append(out[keys.ACTION_CHUNK_KEY].clone()))
        env = with_init_tracker(make_env("PickCube", image_size=64, max_episode_steps=3))
        try:
            with torch.no_grad():
                td = env.rollout(6, make_closed_loop_actor(policy), break_when_any_done=False)
        finally:
            handle.remove()
            env.close()
        assert len(chunks) == 2 and td["next", keys.TRUNCATED_KEY][:, 0].tolist() == [False, False, True] * 2
        first, second = (c.reshape(8, 4) for c in chunks)
        torch.testing.assert_close(td[keys.ACTION_KEY][:3], first[:3])
        torch.testing.assert_close(td[keys.ACTION_KEY][3:], second[:3])
        assert not torch.allclose(first[3:6], second[:3])  # a fresh chunk, not the rest of the old one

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


README = Path(__file__).resolve().parents[2] / "README.md"


def readme_pipeline_example() -> str:
    """The python block under the README's "In your own TorchRL pipeline" heading, as written."""
    text = README.read_text()
    section = text[text.index("## In your own TorchRL pipeline"):]
    return section[section.index("```python\n") + len("```python\n"): section.index("\n```\n")]


class TestTorchRLPipeline:
    def test_the_readme_example_as_written(self):
        """Collect with the actor, chunk the executed actions into targets, store compressed tokens, train the
        decoder on them: the README's code, run against the real simulator."""
        torch.manual_seed(0)
        scope: dict = {}
        exec(compile(readme_pipeline_example(), str(README), "exec"), scope)
        buffer, policy, env = scope["buffer"], scope["policy"], scope["env"]
        env.close()
        assert len(buffer) == 32
        stored = buffer.storage[:]
        assert keys.IMAGE_KEY not in stored.keys(True)
        assert stored[keys.VISUAL_TOKENS_KEY].shape == (32, 32, 128) and stored[keys.VISUAL_TOKENS_KEY].dtype == torch.float32
        # the targets are the executed actions: chunk t starts with action t, and holds t+1.. where no done falls between
        torch.testing.assert_close(stored[keys.ACTION_CHUNK_KEY][:, 0], stored[keys.ACTION_KEY])
        torch.testing.assert_close(stored[keys.ACTION_CHUNK_KEY][:15, 1], stored[keys.ACTION_KEY][1:16])
        assert not stored[keys.ACTION_IS_PAD_KEY][:8].any() and stored[keys.ACTION_IS_PAD_KEY][15, 1:].all()  # window end
        decoder = [p for p in policy.decoder.parameters() if p.requires_grad]
        assert decoder and all(p.grad is not None for p in decoder)
        assert all(p.grad is None for p in policy.model.vision_tower.parameters())  # decoder-only: vision untouched

    def test_the_loss_refuses_rows_without_a_pad_mask(self, policy):
        from tensordict import TensorDict

        rows = TensorDict({keys.ACTION_CHUNK_KEY: torch.zeros(2, 8, 4)}, [2])
        with pytest.raises(KeyError, match="ChunkBCLoss needs 'action_is_pad'"):
            ChunkBCLoss(policy.decoder)(rows)
