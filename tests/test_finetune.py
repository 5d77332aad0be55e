"""Residual RL fine-tuning on the real simulator: the frozen policy inside the env, the residual's bound,
the SAC learner on the training loop, the replay that survives a checkpoint, the script's refusals and
its resume after a kill."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from crl import keys
from crl.envs import get_task, make_env
from crl.finetune import FinetuneConfig, ResidualAgent, ResidualConfig, ResidualPolicy, residual_env, residual_trainer
from crl.finetune.agent import BASE_ACTION_KEY, OBSERVATION_KEY, PRIVILEGED_KEY
from crl.finetune.env import residual_env_factory, residual_sizes
from crl.finetune.run import ROW_KEYS, ExpertResidual, ResidualReplay, transitions
from crl.modules import make_closed_loop_actor
from crl.modules.factory import load_config_group, policy_from_config
from crl.modules.policy import with_init_tracker

ROOT = Path(__file__).resolve().parents[1]
TASK = get_task("PickCube")


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    """A random-weights default-architecture PickCube policy, saved (what ``init=`` names)."""
    env = make_env("PickCube", image_size=64, cameras=["base_camera"], camera_views=TASK.camera_views, proprio=TASK.proprio)
    torch.manual_seed(0)
    policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), env=env)
    env.close()
    return policy.save_pretrained(tmp_path_factory.mktemp("init") / "policy")


@pytest.fixture(scope="module")
def residual(policy_dir):
    """One residual env of that policy (re-planning every 4 steps, the critic reading the cube), shared by the
    tests that only step it: building a rendering scene is most of each test's time."""
    env = residual_env("PickCube", policy_dir, alpha=0.25, replan_interval=4, privileged=["cube"])
    yield env
    env.close()


def small_agent(env, **overrides) -> ResidualAgent:
    sizes = residual_sizes(env)
    return ResidualAgent(ResidualConfig(**sizes, hidden=32, **overrides))


class TestFrozenBasePolicy:
    def test_zero_residual_is_the_bc_policy(self, policy_dir, residual):
        """With r = 0 the env steps exactly as the policy's own closed-loop actor makes it (same actions, states)."""
        from crl.modules import CompressorVLAPolicy

        policy = CompressorVLAPolicy.from_pretrained(policy_dir).eval()
        reference_env = with_init_tracker(make_env("PickCube", image_size=64, cameras=["base_camera"], camera_views=TASK.camera_views,
                                                   proprio=TASK.proprio))
        reference_env.set_seed(5)
        with torch.no_grad():
            reference = reference_env.rollout(10, make_closed_loop_actor(policy, 4))
        reference_env.close()
        agent = small_agent(residual)
        residual.set_seed(5)
        with torch.no_grad(), set_interaction_type(InteractionType.DETERMINISTIC):
            out = residual.rollout(10, ResidualPolicy(agent))  # a fresh agent: its deterministic residual is exactly 0
        assert (out[keys.ACTION_KEY] == 0).all()
        torch.testing.assert_close(out[BASE_ACTION_KEY], reference[keys.ACTION_KEY], rtol=0, atol=0)
        torch.testing.assert_close(out["next", *keys.STATE_KEY], reference["next", *keys.STATE_KEY], rtol=0, atol=0)
        assert (*keys.IMAGE_KEY, "base_camera") not in out.keys(True)  # features travel, not frames
        assert out[OBSERVATION_KEY].shape == (10, agent.config.observation_dim)

    def test_residual_moves_the_action_within_its_bound(self, residual):
        env = residual
        spec = env.base_env.action_spec
        assert env.action_spec.space.low.eq(-1).all() and env.action_spec.space.high.eq(1).all()
        td = env.reset()
        base = td[BASE_ACTION_KEY].clone()
        td[keys.ACTION_KEY] = torch.tensor([1.0, -1.0, 0.5, 0.0])
        applied = env.transform[-1]._inv_call(td.clone())[keys.ACTION_KEY]
        half = (spec.space.high - spec.space.low) / 2
        expected = torch.minimum(torch.maximum(base + 0.25 * td[keys.ACTION_KEY] * half, spec.space.low), spec.space.high)
        expected[3] = base[3]
        torch.testing.assert_close(applied, expected)

    def test_critic_state_names(self, residual):
        from crl.finetune.env import privileged_entries

        assert residual_sizes(residual)["privileged_dim"] == 13  # the cube's pose and velocities
        assert residual.reset()[PRIVILEGED_KEY].shape == (13,)
        assert privileged_entries(residual.base_env, []) == []
        assert ("actors", "cube") in privileged_entries(residual.base_env, "all")
        with pytest.raises(ValueError, match="no_such_actor.*not in PickCube-v1's simulator state; it has .*cube"):
            privileged_entries(residual.base_env, ["no_such_actor"])

    def test_expert_through_the_residual_gets_the_sparse_reward(self, policy_dir):
        """The expert, with a bound wide enough to reach its actions, solves the task through the residual env:
        -1 per step, 0 at the step that succeeds, which terminates the episode."""
        env = residual_env_factory("PickCube", str(policy_dir), alpha=2.0, privileged=[], expert=True)()
        spec = env.base_env.action_spec
        env.set_seed(3)
        with torch.no_grad():
            episode = env.rollout(TASK.max_episode_steps, ExpertResidual(2.0, spec.space.low, spec.space.high), break_when_any_done=True)
        env.close()
        reward, success = episode["next", keys.REWARD_KEY].flatten(), episode["next", keys.SUCCESS_KEY].flatten()
        assert success[-1] and not success[:-1].any()
        assert episode["next", keys.TERMINATED_KEY].flatten()[-1]
        assert reward[:-1].eq(-1).all() and reward[-1] == 0
        rows = transitions(episode, None)
        assert set(ROW_KEYS) <= set(rows.keys(True, True)) and rows.shape[0] == episode.shape[0]


    def test_the_demo_cache_is_named_by_what_the_rows_depend_on(self, policy_dir, tmp_path):
        from crl.finetune.job import demo_cache_dir

        def name(init=policy_dir, replan=4, critic_state=("cube",), **overrides):
            cfg = FinetuneConfig(**{"alpha": 2.0, "demo_episodes": 1, "n_step": 1, **overrides})
            return demo_cache_dir(tmp_path, "PickCube", init, cfg, replan_interval=replan, env_kwargs={}, critic_state=list(critic_state))

        assert name().name.startswith("PickCube-1ep-") and name() == name()
        other, another = tmp_path / "other", tmp_path / "another"
        shutil.copytree(policy_dir, other)
        weights = bytearray((other / "model.safetensors").read_bytes())
        weights[-1] ^= 1  # one bit of one weight
        (other / "model.safetensors").write_bytes(bytes(weights))
        shutil.copytree(policy_dir, another)
        config = json.loads((another / "config.json").read_text())
        (another / "config.json").write_text(json.dumps({**config, "_note": "another config, the same weights"}))
        assert name(init=shutil.copytree(policy_dir, tmp_path / "copy")) == name()  # a copy of the policy: the same rows
        assert len({name(), name(alpha=1.0), name(n_step=3), name(reward="dense"), name(replan=8), name(seed=1), name(init=other),
                    name(init=another), name(critic_state=())}) == 9

    @pytest.mark.slow  # ~25 s: a rendering scene, the frozen policy and the expert's simulator for one episode
    def test_the_experts_rows_are_kept_and_reused(self, policy_dir, tmp_path):
        """``collect_demos`` with a cache writes the expert's rows there; the next run of the same settings loads
        them without building an env."""
        from crl.finetune.job import demo_cache_dir
        from crl.finetune.run import collect_demos

        cfg = FinetuneConfig(alpha=2.0, demo_episodes=1, n_step=1)
        cache = demo_cache_dir(tmp_path, "PickCube", policy_dir, cfg, replan_interval=4, env_kwargs={}, critic_state=[])
        factory = residual_env_factory("PickCube", str(policy_dir), alpha=2.0, replan_interval=4, privileged=[], expert=True)
        first = ResidualReplay(capacity=500, batch_size=8)
        summary = collect_demos(factory, first, cfg, None, cache=cache)
        assert summary["success_rate"] == 1.0 and summary["rows"] == len(first.demos) > 0 and summary["cached"] is None
        rewards = first.demos.storage[: len(first.demos)]["next", keys.REWARD_KEY].flatten()
        assert rewards[:-1].eq(-1).all() and rewards[-1] == 0  # -1 per step, 0 at the success that ends the episode

        def no_env():
            raise AssertionError("a cached run built an env")

        again = ResidualReplay(capacity=500, batch_size=8)
        reloaded = collect_demos(no_env, again, cfg, None, cache=cache)
        assert reloaded["cached"] == str(cache) and reloaded["rows"] == summary["rows"]
        stored, loaded = first.demos.storage[: len(first.demos)], again.demos.storage[: len(again.demos)]
        for key in ROW_KEYS:
            torch.testing.assert_close(loaded[key], stored[key], rtol=0, atol=0)


class TestConfig:
    @pytest.mark.parametrize("bad, message", [
        (dict(algo="ppo2"), "finetune.algo='ppo2'; expected one of"),
        (dict(alpha=0.0), "finetune.alpha=0.0 must be > 0"),
        (dict(utd=0.3, frames_per_batch=5, collectors=1), "frames_per_batch x utd = 1.5 must be a whole number"),
        (dict(frames_per_batch=201, collectors=2), "divisible by finetune.collectors=2"),
        (dict(reward="shaped"), "finetune.reward='shaped'"),
        (dict(bc_weight=-1.0), "finetune.bc_weight=-1.0 must be >= 0"),
    ])
    def test_refused(self, bad, message):
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
            FinetuneConfig(**bad)

    def test_unknown_key_and_suite(self):
        from crl.finetune.job import check_finetune_config

        cfg = OmegaConf.create({"env": {"id": "PickCube"}, "init": None, "finetune": {"alphaa": 1}})
        with pytest.raises(ValueError, match=r"unknown finetune setting\(s\) \['alphaa'\]"):
            check_finetune_config(cfg)
        cfg = OmegaConf.create({"env": {"id": "ColorSuite"}, "init": None, "finetune": {}})
        with pytest.raises(ValueError, match="ColorSuite is a suite"):
            check_finetune_config(cfg)


class TestResidualLoss:
    def test_warm_up_then_td3_bc_anchor(self):
        """While warming only the critics' loss; then SAC's three, and with ``bc_weight`` the actor's SAC term scaled
        to ``q_weight`` and ``loss_residual_bc`` = ``bc_weight * |tanh(loc) - a|^2`` (a fresh actor's loc is 0)."""
        from crl.finetune.run import ResidualLoss

        torch.manual_seed(0)
        agent = ResidualAgent(ResidualConfig(observation_dim=6, action_dim=2, privileged_dim=3, hidden=16))
        B = 8
        batch = TensorDict({OBSERVATION_KEY: torch.randn(B, 6), PRIVILEGED_KEY: torch.randn(B, 3), keys.ACTION_KEY: torch.rand(B, 2) * 2 - 1,
                            ("next", *OBSERVATION_KEY): torch.randn(B, 6), ("next", *PRIVILEGED_KEY): torch.randn(B, 3),
                            ("next", keys.REWARD_KEY): -torch.ones(B, 1), ("next", keys.DONE_KEY): torch.zeros(B, 1, dtype=torch.bool),
                            ("next", keys.TERMINATED_KEY): torch.zeros(B, 1, dtype=torch.bool)}, [B])
        loss = ResidualLoss(agent.loss, actor_params=agent.actor.module[0], bc_weight=0.5, q_weight=2.0)
        assert set(k for k in loss(batch).keys() if k.startswith("loss_")) == {"loss_qvalue"}
        assert set(loss.stats) == {"entropy"} and set(loss.values(batch)) == {"q_online"}  # no demo_row mask: all online
        batch.set(keys.DEMO_ROW_KEY, torch.arange(B) >= B - 2)
        loss.warming = False
        out = loss(batch)
        assert set(k for k in out.keys() if k.startswith("loss_")) == {"loss_actor", "loss_qvalue", "loss_alpha", "loss_residual_bc"}
        assert {"residual_abs", "residual_scale"} <= set(loss.stats) and set(loss.values(loss.last_batch)) == {"q_online", "q_demo"}
        assert float(out["loss_actor"].abs()) == pytest.approx(2.0)
        assert float(out["loss_residual_bc"]) == pytest.approx(0.5 * float(batch[keys.ACTION_KEY].pow(2).sum(-1).mean()))
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        assert agent.actor.module[0].module[0][-1].weight.grad.abs().sum() > 0
        assert ResidualLoss(agent.loss).bc_weight == 0  # the default: SAC alone
        with pytest.raises(ValueError, match="needs the actor's loc / scale module"):
            ResidualLoss(agent.loss, bc_weight=1.0)

    def test_a_fixed_scale_fixes_the_temperature(self):
        """With ``learn_std`` false the temperature is no parameter and no loss: the fixed scale's entropy is below
        SAC's target (-action_dim), so a learnt temperature would grow without bound."""
        from crl.finetune.run import ResidualLoss

        fixed = ResidualAgent(ResidualConfig(observation_dim=6, action_dim=2, hidden=16, init_std=0.05, learn_std=False, entropy_init=0.001))
        learnt = ResidualAgent(ResidualConfig(observation_dim=6, action_dim=2, hidden=16, init_std=0.05, learn_std=True, entropy_init=0.001))
        assert "loss.log_alpha" in dict(learnt.named_parameters()) and "loss.log_alpha" not in dict(fixed.named_parameters())
        assert "loss.log_alpha" in fixed.state_dict()  # still saved: a checkpoint loads either way
        assert float(fixed.loss.log_alpha.exp()) == pytest.approx(0.001)
        B = 8
        batch = TensorDict({OBSERVATION_KEY: torch.randn(B, 6), keys.ACTION_KEY: torch.rand(B, 2) * 2 - 1,
                            ("next", *OBSERVATION_KEY): torch.randn(B, 6), ("next", keys.REWARD_KEY): -torch.ones(B, 1),
                            ("next", keys.DONE_KEY): torch.zeros(B, 1, dtype=torch.bool),
                            ("next", keys.TERMINATED_KEY): torch.zeros(B, 1, dtype=torch.bool)}, [B])
        loss = ResidualLoss(fixed.loss, actor_params=fixed.actor.module[0], bc_weight=1.0)
        loss.warming = False
        assert "loss_alpha" not in loss(batch).keys()
        learning = ResidualLoss(learnt.loss, actor_params=learnt.actor.module[0], bc_weight=1.0)
        learning.warming = False
        assert "loss_alpha" in learning(batch).keys()


    def test_a_learnt_temperatures_checkpoint_is_refused_clearly_by_a_fixed_one(self, tmp_path):
        """A learn_std=false run written while its temperature was learnt (log_alpha trained), resumed now that it is
        fixed: the same config, one tensor fewer in the optimizer, refused before torch's own size error."""
        from crl.finetune.run import ResidualLoss
        from crl.training import TrainConfig, Trainer

        B = 16
        rows = TensorDict({OBSERVATION_KEY: torch.randn(B, 6), keys.ACTION_KEY: torch.rand(B, 2) * 2 - 1,
                           ("next", *OBSERVATION_KEY): torch.randn(B, 6), ("next", keys.REWARD_KEY): -torch.ones(B, 1),
                           ("next", keys.DONE_KEY): torch.zeros(B, 1, dtype=torch.bool),
                           ("next", keys.TERMINATED_KEY): torch.zeros(B, 1, dtype=torch.bool)}, [B])

        def trainer(learnt_temperature: bool) -> Trainer:
            torch.manual_seed(0)
            agent = ResidualAgent(ResidualConfig(observation_dim=6, action_dim=2, hidden=16, learn_std=False))
            if learnt_temperature:  # what a learn_std=false agent was before commit d1c97ad: log_alpha a parameter
                log_alpha = agent.loss._buffers.pop("log_alpha")
                agent.loss.log_alpha = torch.nn.Parameter(log_alpha.clone())
            replay = ResidualReplay(capacity=B, batch_size=8)
            replay.online.extend(rows)
            loss = ResidualLoss(agent.loss, actor_params=agent.actor.module[0])
            loss.warming = False
            cfg = TrainConfig(steps=2, batch_size=8, warmup_steps=0, log_every=1, eval_every=100, eval_episodes=0, checkpoint_every=100)
            return Trainer(ResidualPolicy(agent), cfg, sampler=replay, losses=[loss], run_dir=tmp_path, identity={"task": "PickCube"})

        first = trainer(True)
        first.run()
        first.save_checkpoint()
        with pytest.raises(ValueError, match=r"tensors in its groups \['decay', 'no_decay'\]; this run trains .*learn_std=false"):
            trainer(False).maybe_resume()
        assert trainer(True).maybe_resume()  # the same settings resume

    @pytest.mark.slow  # ~40 s alone: 400 SAC updates (TorchRL's SACLoss costs ~0.1 s a call here)
    def test_the_anchor_keeps_the_residual_where_the_rows_are(self):
        """SAC on a critic that sees no success (every reward -1) moves the residual's mean off the rows' own within
        a few hundred updates, and a learnt scale grows; TD3+BC's anchor and a fixed scale keep both (the measured
        runs: docs/experiments/2026-12-25-residual-finetune.md)."""
        from crl.finetune.run import ResidualLoss

        def train(bc_weight: float, learn_std: bool) -> dict:
            torch.manual_seed(0)
            agent = ResidualAgent(ResidualConfig(observation_dim=8, action_dim=2, hidden=32, init_std=0.05, learn_std=learn_std))
            loss = ResidualLoss(agent.loss, actor_params=agent.actor.module[0], bc_weight=bc_weight)
            loss.warming = False
            optimizer = torch.optim.AdamW(agent.parameters(), lr=3e-4, weight_decay=0.0)
            obs, actions = torch.randn(512, 8), 0.05 * torch.randn(512, 2)  # rows of the initial residual's exploration
            for _ in range(200):
                i = torch.randint(0, 512, (64,))
                batch = TensorDict({OBSERVATION_KEY: obs[i], keys.ACTION_KEY: actions[i], ("next", *OBSERVATION_KEY): obs[i],
                                    ("next", keys.REWARD_KEY): -torch.ones(64, 1), ("next", keys.DONE_KEY): torch.zeros(64, 1, dtype=torch.bool),
                                    ("next", keys.TERMINATED_KEY): torch.zeros(64, 1, dtype=torch.bool)}, [64])
                optimizer.zero_grad()
                sum(v for k, v in loss(batch).items() if k.startswith("loss_")).backward()
                optimizer.step()
            return loss.stats

        sac, anchored = train(0.0, True), train(1.0, False)
        assert sac["residual_abs"] > 0.1 and sac["residual_scale"] > 0.1, sac
        assert anchored["residual_abs"] < 0.05 and anchored["residual_scale"] == pytest.approx(0.05), anchored


class TestReplay:
    def test_demo_share_and_round_trip(self, tmp_path):
        replay = ResidualReplay(capacity=50, batch_size=200, demo_share=0.5, seed=0)
        rows = lambda n, v: TensorDict({"x": torch.full((n, 1), float(v))}, [n])  # noqa: E731
        replay.online.extend(rows(80, 1.0))  # past capacity: the writer wraps
        replay.demos.extend(rows(10, 2.0))
        batch = replay.sample()
        share = float((batch["x"] == 2.0).float().mean())
        assert 0.35 < share < 0.65
        assert torch.equal(batch[keys.DEMO_ROW_KEY], batch["x"].squeeze(-1) == 2.0)  # the mask the critics' statistics split by
        replay.dumps(tmp_path)
        again = ResidualReplay(capacity=50, batch_size=8)
        again.loads(tmp_path)
        assert len(again.online) == 50 and len(again.demos) == 10
        assert again.online.writer._cursor == replay.online.writer._cursor
        torch.testing.assert_close(again.online.storage[:50]["x"], replay.online.storage[:50]["x"])


    def test_n_step_rows_take_the_flags_of_the_step_they_bootstrap_from(self):
        """MultiStep's rows: a row k < n steps before a success is terminal (no bootstrap from the terminal
        state); a row cut by the batch's end bootstraps from the batch's last next observation."""
        from torchrl.data.postprocs import MultiStep

        T, ended = 8, 3
        obs = torch.arange(T, dtype=torch.float32).unsqueeze(-1)
        done = torch.zeros(T, 1, dtype=torch.bool)
        done[ended] = True
        batch = TensorDict({OBSERVATION_KEY: obs, PRIVILEGED_KEY: obs, keys.ACTION_KEY: torch.zeros(T, 1),
                            ("next", *OBSERVATION_KEY): obs + 1, ("next", *PRIVILEGED_KEY): obs + 1,
                            ("next", keys.REWARD_KEY): -torch.ones(T, 1), ("next", keys.DONE_KEY): done.clone(),
                            ("next", keys.TERMINATED_KEY): done.clone(), ("collector", "traj_ids"): torch.tensor([0] * 4 + [1] * 4)}, [T])
        rows = transitions(batch, MultiStep(gamma=0.9, n_steps=3))
        assert rows["steps_to_next_obs"].flatten().tolist() == [3, 3, 2, 1, 3, 3, 2, 1]
        assert rows["next", *OBSERVATION_KEY].flatten().tolist() == [3, 4, 4, 4, 7, 8, 8, 8]
        assert rows["next", keys.TERMINATED_KEY].flatten().tolist() == [False, True, True, True, False, False, False, False]
        assert rows["next", keys.DONE_KEY].flatten().tolist() == [False, True, True, True, False, False, False, False]
        torch.testing.assert_close(rows["next", keys.REWARD_KEY].flatten(), torch.tensor([-2.71, -2.71, -1.9, -1.0] * 2))


class TestOnTheLoop:
    def test_critics_warm_up_then_the_actor_moves(self, policy_dir, tmp_path):
        """The SAC phase on the one training loop: the critics alone for critic_warmup updates (the actor's
        weights unchanged, its residual still 0), then all three losses; the buffer and the env steps are in
        the checkpoint, and a resume restores them."""
        cfg = FinetuneConfig(env_steps=60, frames_per_batch=20, utd=1, learning_starts=20, critic_warmup=20, batch_size=16, hidden=32,
                             collectors=1, eval_every=1000, eval_episodes=0, checkpoint_every=20, log_every=5)
        factory = residual_env_factory("PickCube", str(policy_dir), alpha=0.25, replan_interval=4)
        probe = factory()
        torch.manual_seed(0)
        agent = ResidualAgent(cfg.residual_config(residual_sizes(probe), replan_interval=4, privileged=[], base=str(policy_dir)))
        probe.close()
        actor_before = {k: v.clone() for k, v in agent.actor.state_dict().items()}
        trainer, collection, _ = residual_trainer(agent, cfg, factory=factory, run_dir=tmp_path, task="PickCube")
        try:
            trainer.run(until=20)
            for k, v in agent.actor.state_dict().items():
                torch.testing.assert_close(v, actor_before[k], rtol=0, atol=0)
            assert all(set(k for k in row if k.startswith("loss_")) == {"loss_qvalue"} for row in trainer.history)
            trainer.run()
        finally:
            collection.shutdown()
        # the defaults: TD3+BC's anchor, and a fixed scale with a fixed temperature (no loss_alpha)
        assert {"loss_actor", "loss_qvalue", "loss_residual_bc"} <= set(trainer.history[-1]) and "loss_alpha" not in trainer.history[-1]
        assert {"q_online", "residual_abs", "residual_scale"} <= set(trainer.history[-1])  # the critics' value of the rows, logged
        assert any(not torch.equal(v, actor_before[k]) for k, v in agent.actor.state_dict().items())
        assert collection.env_steps == 60 and len(collection.replay.online) == 60
        assert [row["env_steps"] for row in trainer.history if "env_steps" in row] == [20, 40, 60]  # the rows after each collection

        agent2 = ResidualAgent(agent.config)
        trainer2, collection2, _ = residual_trainer(agent2, cfg, factory=factory, run_dir=tmp_path, task="PickCube")
        assert trainer2.maybe_resume() and trainer2.step == 60
        assert collection2.env_steps == 60 and len(collection2.replay.online) == 60
        for k, v in agent.state_dict().items():
            torch.testing.assert_close(agent2.state_dict()[k], v, rtol=0, atol=0)


class TestChunkPPO:
    def test_collects_chunks_and_trains_the_head_alone(self, policy_dir, tmp_path):
        """One decision = replan_interval actions through TorchRL's MultiAction (rewards summed, -1 per step);
        ClipPPOLoss + GAE on the loop move the head and the log-std and nothing else of the VLA; the published
        policy is a plain Compressor-VLA directory."""
        from crl.finetune.ppo import ChunkPPOAgent, PPOConfig, SAMPLE_KEY, chunk_env_factory, ppo_trainer
        from crl.modules import CompressorVLA, CompressorVLAPolicy

        policy = CompressorVLAPolicy.from_pretrained(policy_dir)
        ppo = PPOConfig(decisions_per_batch=6, minibatch=3, epochs=1)
        factory = chunk_env_factory("PickCube", policy, steps=4, privileged=["cube"])
        agent = ChunkPPOAgent(policy.model, ppo.settings(steps=4, action_dim=4, privileged_dim=13, gamma=0.97))
        before = {k: v.clone() for k, v in policy.model.state_dict().items()}
        trainer, collection = ppo_trainer(agent, ppo, factory=factory, decisions=12, lr=1e-3, run_dir=tmp_path, task="PickCube",
                                          log_every=1)
        try:
            trainer.run()
        finally:
            collection.shutdown()
        assert trainer.step == 4 and collection.decisions == 12 and collection.env_steps == 48  # no episode ends in 48 steps
        assert {"loss_objective", "loss_critic"} <= set(trainer.history[-1])
        batch = collection.sampler.batch
        assert batch[SAMPLE_KEY].shape == (6, 16) and batch["next", "reward"].eq(-4).all()  # 4 steps, -1 each
        moved = {k for k, v in policy.model.state_dict().items() if not torch.equal(v, before[k])}
        assert moved and all(k.startswith("action_head.") for k in moved), sorted(moved)[:5]
        published = CompressorVLA.from_pretrained(tmp_path / "last" / "policy" / "vla")
        for k, v in published.state_dict().items():
            torch.testing.assert_close(v, policy.model.state_dict()[k], rtol=0, atol=0)


def run_finetune(*overrides, timeout=600):
    return subprocess.run([sys.executable, "scripts/finetune.py", "env=PickCube", "+experiment=smoke", "logger.backend=csv", *overrides],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
class TestScript:
    def test_refusals_before_any_simulation(self, policy_dir, tmp_path):
        """Each refused before an env is built, naming the value (and nothing is written)."""
        for override, message in [("finetune.algo=ppo2", "finetune.algo='ppo2'"), ("finetune.alpha=-1", "finetune.alpha=-1"),
                                  (f"init={tmp_path / 'nothing'}", "holds no policy")]:
            done = run_finetune(f"init={policy_dir}", override, f"checkpoint_dir={tmp_path / 'run'}", timeout=120)
            assert done.returncode != 0 and message in done.stderr + done.stdout, done.stderr[-2000:]
            assert not (tmp_path / "run").exists()

    def test_init_for_another_task(self, tmp_path):
        """A TwoRobotPickCube policy (8-D actions) refused on PickCube before any collection."""
        env = make_env("TwoRobotPickCube", image_size=64)
        policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), env=env)
        env.close()
        policy.save_pretrained(tmp_path / "two_arm")
        done = run_finetune(f"init={tmp_path / 'two_arm'}", f"checkpoint_dir={tmp_path / 'run'}", timeout=300)
        assert done.returncode != 0 and "8-D actions" in done.stderr and "another task" in done.stderr, done.stderr[-2000:]
        assert not (tmp_path / "run" / "last").exists()

    def test_killed_run_resumes_with_its_buffer(self, policy_dir, tmp_path):
        """kill -9 after the first checkpoint; the rerun resumes there with the rows collected, and finishes."""
        run_dir = tmp_path / "run"
        args = [sys.executable, "scripts/finetune.py", "env=PickCube", "+experiment=smoke", "logger.backend=csv", f"init={policy_dir}",
                f"checkpoint_dir={run_dir}", "finetune.env_steps=2000", "finetune.checkpoint_every=50", "finetune.eval_every=100000"]
        process = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.time() + 400
        while not (run_dir / "last" / "finetune.json").exists() and time.time() < deadline:
            time.sleep(1)
        time.sleep(2)
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        saved = json.loads((run_dir / "last" / "finetune.json").read_text())
        assert saved["env_steps"] > 0
        done = run_finetune(f"init={policy_dir}", f"checkpoint_dir={run_dir}", "finetune.env_steps=2000", "finetune.checkpoint_every=50",
                            "finetune.eval_every=100000")
        assert done.returncode == 0, done.stderr[-3000:]
        assert f"at {saved['env_steps']} env steps" in done.stdout and "[crl.train] resumed" in done.stdout
        results = json.loads((run_dir / "results.json").read_text())
        assert results["env_steps"] == 2000 and results["updates"] == 1000

    def test_two_collector_processes(self, policy_dir, tmp_path):
        done = run_finetune(f"init={policy_dir}", f"checkpoint_dir={tmp_path / 'run'}", "finetune.collectors=2")
        assert done.returncode == 0, done.stderr[-3000:]
        results = json.loads((tmp_path / "run" / "results.json").read_text())
        assert results["env_steps"] == 100 and results["episodes"] == 2
