"""DAgger on the real simulator: expert labels through a TorchRL collector, beta-mixing, the demo +
correction buffer, rounds that resume with their buffer, and the script's refusals."""

import importlib.util
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer

from crl import keys
from crl.correction import (CorrectionConfig, DAgger, DemoAndCorrectionReplay, correction_rows, make_correction_env, plot_rounds, round_curves,
                            round_success_label)
from crl.data.dataset import load_demo_dataset
from crl.distributed import Distributed
from crl.envs import get_task
from crl.envs.tasks import get_suite
from crl.experts import ExpertMixer
from crl.modules import CompressorVLA
from crl.modules.factory import load_config_group, policy_from_config
from crl.training import TrainConfig
from tests.test_distributed import torchrun

ROOT = Path(__file__).resolve().parents[1]


def smoke_policy(dataset):
    torch.manual_seed(0)
    policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4,
                                proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], proprio=dataset.meta["proprio"],
                                camera_views=get_task("PickCube").camera_views)
    policy.model.set_normalization(**dataset.stats)
    return policy


def free_port_pair() -> int:
    """A TCP port that is free, with the next one free too."""
    import socket

    for _ in range(50):
        with socket.socket() as probe:
            probe.bind(("", 0))
            port = probe.getsockname()[1]
        try:
            with socket.socket() as a, socket.socket() as b:
                a.bind(("", port))
                b.bind(("", port + 1))
            return port
        except OSError:
            continue
    raise RuntimeError("no two consecutive free TCP ports found")


@pytest.fixture(scope="module")
def dataset(smoke_cache):
    return load_demo_dataset(smoke_cache, chunk_size=8, proprio=get_task("PickCube").proprio)


class TestExpertMixer:
    def chunks(self):
        td = TensorDict({keys.ACTION_CHUNK_KEY: torch.zeros(64, 8, 4), keys.EXPERT_CHUNK_KEY: torch.ones(64, 8, 4)}, [64])
        return td

    def test_beta_is_the_share_of_expert_chunks(self):
        for beta, low, high in ((0.0, 0, 0), (1.0, 64, 64), (0.5, 20, 44)):
            out = ExpertMixer(beta)(self.chunks())
            acted = out[keys.EXPERT_ACTED_CHUNK_KEY][:, 0, 0]
            assert low <= int(acted.sum()) <= high, beta
            assert torch.equal(out[keys.ACTION_CHUNK_KEY][:, 0, 0], acted.float())  # the picked chunk is the executed one
            assert torch.equal(out[keys.ACTION_KEY], out[keys.ACTION_CHUNK_KEY][:, 0])

    def test_bad_input(self):
        with pytest.raises(ValueError, match=r"beta=1.5 must be in \[0, 1\]"):
            ExpertMixer(1.5)
        with pytest.raises(KeyError, match="add ExpertLabels to the env's transforms"):
            ExpertMixer(0.5)(TensorDict({keys.ACTION_CHUNK_KEY: torch.zeros(2, 8, 4)}, [2]))


class TestCollectedLabels:
    @pytest.mark.slow  # ~30 s: a collector and the labeller; TestDAgger's fast cases collect through the same path
    def test_every_collected_state_carries_the_experts_chunk(self, dataset):
        """With beta=1 the expert drives: each executed action is the label of the state it was taken in, and the
        last states before success carry padded labels."""
        policy = smoke_policy(dataset)
        env = make_correction_env("PickCube", policy)
        collector = Collector(env, ExpertMixer.chunked_actor(policy, ExpertMixer(1.0)), frames_per_batch=60, total_frames=60)
        try:
            batch = next(iter(collector))
        finally:
            collector.shutdown()
        chunk, is_pad = batch[keys.EXPERT_CHUNK_KEY], batch[keys.EXPERT_IS_PAD_KEY]
        assert chunk.shape == (60, 8, 4) and is_pad.shape == (60, 8) and batch[keys.EXPERT_ACTED_KEY].all()
        # the executed action was planned up to 7 steps earlier, on the copy: its physics drifts by < 1 mm
        torch.testing.assert_close(batch[keys.ACTION_KEY], chunk[:, 0], atol=1e-2, rtol=0)
        success = batch["next", keys.SUCCESS_KEY].reshape(-1)
        assert success.any(), "the expert solves PickCube within 60 steps"
        end = int(success.nonzero()[0])
        assert is_pad[end].tolist() == [False] + [True] * 7  # one step to success, then padding
        assert not is_pad[: end - 7].any()
        rows = correction_rows(batch, policy.config.cameras, ["another instruction", get_task("PickCube").instruction])
        assert torch.equal(rows[keys.ACTION_CHUNK_KEY], chunk) and rows[(*keys.IMAGE_KEY, "base_camera")].dtype == torch.uint8
        assert rows[keys.INSTRUCTION_ID_KEY].tolist() == [1] * 60  # the id of the instruction the env gave
        with pytest.raises(ValueError, match="not among the dataset's"):
            correction_rows(batch, policy.config.cameras, ["another instruction"])

    # slow tier: 33 s, and inside the whole fast suite its worker failed to start once (torch's shared-memory
    # rebuild in the spawned worker: "unable to resize file ... Invalid argument"); it passed alone. Issue 17's note.
    @pytest.mark.slow
    def test_two_collector_processes_fill_the_buffer_as_one_does(self, dataset):
        """TorchRL's MultiSyncCollector (two simulator processes, each with its labeller) gives rows
        with the same keys, shapes and dtypes; the mixer's beta reaches the workers' copies."""
        from crl.correction import make_correction_collector

        policy = smoke_policy(dataset)
        rows = {}
        for collectors in (1, 2):
            mixer = ExpertMixer(0.0)
            collector = make_correction_collector("PickCube", policy, ExpertMixer.chunked_actor(policy, mixer), frames_per_batch=16,
                                                  total_frames=32, collectors=collectors, seed=0)
            try:
                batches = iter(collector)
                mixer.beta = 1.0  # set after the workers were made: the sync must carry it
                if collectors > 1:
                    collector.update_policy_weights_()
                batch = next(batches)
            finally:
                collector.shutdown()
            assert batch.numel() == 16 and batch[keys.EXPERT_ACTED_KEY].all(), collectors
            rows[collectors] = correction_rows(batch, policy.config.cameras)
        one, two = rows[1], rows[2]
        assert set(one.keys(True, True)) == set(two.keys(True, True))
        for key in one.keys(True, True):
            assert (one[key].shape, one[key].dtype) == (two[key].shape, two[key].dtype), key
        assert two[keys.STATE_KEY].shape[0] == 16 and not torch.equal(two[keys.STATE_KEY][:8], two[keys.STATE_KEY][8:])

    @pytest.mark.slow  # three simulators: the layout batch in this process, then two workers
    def test_a_distributed_collector_fills_the_buffer_as_one_does(self, dataset, monkeypatch):
        """TorchRL's DistributedCollector (two workers started as processes on this machine, gloo) gives
        rows with the keys, shapes and dtypes of one local collector; weights and beta set after the
        workers started reach them before each batch; the workers collect from different scenes."""
        from crl.correction import make_correction_collector

        monkeypatch.setenv("TCP_PORT", str(free_port_pair()))  # TorchRL's group on the port, its store on the next one
        policy = smoke_policy(dataset)
        rows = {}
        for backend in ("local", "distributed"):
            mixer = ExpertMixer(0.0)
            collector = make_correction_collector("PickCube", policy, ExpertMixer.chunked_actor(policy, mixer), frames_per_batch=16,
                                                  total_frames=32, collectors=1 if backend == "local" else 2, seed=0,
                                                  backend=backend)
            try:
                batches = iter(collector)
                assert not next(batches)[keys.EXPERT_ACTED_KEY].any()
                mixer.beta = 1.0  # after the workers were made: the weight sync must carry it
                if backend == "distributed":  # a local collector runs the actor itself
                    collector.update_policy_weights_()
                batch = next(batches)
            finally:
                collector.shutdown()
            assert batch.numel() == 16 and batch[keys.EXPERT_ACTED_KEY].all(), backend
            rows[backend] = correction_rows(batch, policy.config.cameras, [get_task("PickCube").instruction])
        one, two = rows["local"], rows["distributed"]
        assert set(one.keys(True, True)) == set(two.keys(True, True))
        for key in one.keys(True, True):
            assert (one[key].shape, one[key].dtype) == (two[key].shape, two[key].dtype), key
        assert not torch.equal(two[keys.STATE_KEY][:8], two[keys.STATE_KEY][8:])  # each worker its own scene
        assert two[keys.INSTRUCTION_ID_KEY].tolist() == [0] * 16


class TestDemoAndCorrectionReplay:
    def rows(self, n, value):
        return TensorDict({keys.STATE_KEY: torch.full((n, 2), float(value)), keys.ACTION_CHUNK_KEY: torch.zeros(n, 8, 4)}, [n])

    def test_capacity_evicts_the_oldest_corrections_and_keeps_the_demos(self):
        replay = DemoAndCorrectionReplay(self.rows(10, 0), capacity=6, batch_size=400)
        replay.extend(self.rows(4, 1))
        replay.extend(self.rows(4, 2))  # 8 rows into 6: two of the first batch go
        stored = replay.corrections.storage[:][keys.STATE_KEY][:, 0]
        assert sorted(stored.tolist()) == [1, 1, 2, 2, 2, 2] and len(replay.demos) == 10 and len(replay) == 16
        sample = replay.sample()[keys.STATE_KEY][:, 0]
        assert 0.55 < float((sample == 0).float().mean()) < 0.70  # uniform over the 16 rows: the 10 demos are 62.5%
        assert set(sample.tolist()) == {0.0, 1.0, 2.0}

    def test_a_fixed_correction_share_sets_each_batch_whatever_the_buffer_holds(self):
        replay = DemoAndCorrectionReplay(self.rows(10, 0), capacity=100, batch_size=2000, correction_share=0.2)
        assert (replay.sample()[keys.STATE_KEY][:, 0] == 0).all()  # no corrections yet: demos only
        replay.extend(self.rows(90, 1))  # uniform would draw 90% corrections
        share = float((replay.sample()[keys.STATE_KEY][:, 0] == 1).float().mean())
        assert 0.17 < share < 0.23
        replay.correction_share = 1.0
        assert (replay.sample()[keys.STATE_KEY][:, 0] == 1).all()

    def test_a_correction_share_outside_zero_to_one_is_refused(self):
        with pytest.raises(ValueError, match=r"correct.correction_share=1.5 must be in \[0, 1\]"):
            CorrectionConfig(correction_share=1.5)

    def test_rows_need_the_demo_keys(self):
        replay = DemoAndCorrectionReplay(self.rows(4, 0), capacity=4, batch_size=2)
        with pytest.raises(KeyError, match="correction rows lack"):
            replay.extend(TensorDict({keys.STATE_KEY: torch.zeros(2, 2)}, [2]))


class TestDAgger:
    @pytest.mark.slow  # 43 s: two DAgger rounds, interrupted and resumed
    def test_rounds_run_and_resume_with_their_buffer(self, dataset, tmp_path):
        cfg = CorrectionConfig(rounds=2, frames_per_round=12, steps_per_round=2, eval_episodes=0, capacity=100)
        train = TrainConfig(batch_size=4, log_every=1)
        first = DAgger(smoke_policy(dataset), dataset, cfg, train, run_dir=tmp_path, task="PickCube", evaluate=None)
        rounds = first.run()
        assert [r["round"] for r in rounds] == [1, 2] and rounds[0]["beta"] == 0.5 and rounds[1]["beta"] == 0.25
        assert len(first.replay.corrections) == 24 and first.trainer.step == 4
        stored = first.replay.corrections.storage[:24].clone()

        cfg3 = CorrectionConfig(rounds=3, frames_per_round=12, steps_per_round=2, eval_episodes=0, capacity=100)
        again = DAgger(smoke_policy(dataset), dataset, cfg3, train, run_dir=tmp_path, task="PickCube", evaluate=None)
        assert again.maybe_resume() and again.round == 2 and again.trainer.step == 4
        assert (again.replay.corrections.storage[:24] == stored).all()  # the same rows, in the same slots
        again.run()
        assert again.round == 3 and len(again.replay.corrections) == 36 and again.trainer.step == 6

    @staticmethod
    def token_round(dataset, tmp_path, frames: int):
        """One DAgger round with ``replay="tokens"``: every buffer holds tokens, not frames, and the decoder alone
        (its embeddings aside) trained. Returns the run and its config."""
        cfg = CorrectionConfig(rounds=1, frames_per_round=frames, steps_per_round=3, eval_episodes=0, capacity=100)
        policy = smoke_policy(dataset)
        before = {n: p.detach().clone() for n, p in policy.model.named_parameters()}
        dagger = DAgger(policy, dataset, cfg, TrainConfig(batch_size=4, log_every=1), run_dir=tmp_path, task="PickCube",
                        evaluate=None, replay="tokens")
        dagger.run()
        for buffer, rows in ((dagger.replay.demos, len(dataset.data)), (dagger.replay.corrections, frames)):
            if not rows:
                continue
            stored = buffer.storage[:]
            assert keys.IMAGE_KEY not in stored.keys(True) and len(stored) == rows
            assert stored[keys.VISUAL_TOKENS_KEY].shape[1:] == (32, 128) and stored[keys.VISUAL_TOKENS_KEY].dtype == torch.float32
        changed = {n for n, p in policy.model.named_parameters() if not torch.equal(p, before[n])}
        decoder = {n for n, p in policy.model.named_parameters() if any(p is q for q in policy.decoder.parameters())}
        encoder_only = {n for n, p in policy.model.named_parameters() if not any(p is q for q in policy.decoder.parameters())}
        embeddings = {n for n in decoder if "embed_tokens" in n}
        assert changed and changed <= decoder - embeddings and not changed & encoder_only
        assert "action_head.net.1.weight" in changed
        return dagger, cfg

    def test_token_replay_encodes_the_demos_and_trains_the_decoder_only(self, dataset, tmp_path):
        """The fast half of the next test (no collector): the demos stored as tokens, the decoder alone trained."""
        self.token_round(dataset, tmp_path, frames=0)

    @pytest.mark.slow  # ~30 s: a collector round into the memory-mapped token buffer, then two resumes
    def test_token_replay_stores_tokens_on_disk_and_trains_the_decoder_only(self, dataset, tmp_path):
        dagger, cfg = self.token_round(dataset, tmp_path, frames=12)
        policy = dagger.policy
        assert isinstance(dagger.replay.corrections.storage, LazyMemmapStorage)
        assert list((tmp_path / "token_buffer").rglob("*.memmap"))  # on disk, under the run directory
        # tokens, the chunk (8 x 4 float), its padding mask (8 bool), the state, the instruction id (int64)
        assert dagger.bytes_per_row == 32 * 128 * 4 + 8 * 4 * 4 + 8 + dataset.data[keys.STATE_KEY].shape[-1] * 4 + 8

        resumed = DAgger(smoke_policy(dataset), dataset, cfg, TrainConfig(batch_size=4), run_dir=tmp_path, task="PickCube",
                         evaluate=None, replay="tokens")  # over the memory-mapped files the first run left
        assert resumed.maybe_resume() and len(resumed.replay.corrections) == 12

        images = DAgger(smoke_policy(dataset), dataset, cfg, TrainConfig(batch_size=4), run_dir=tmp_path, task="PickCube",
                        evaluate=None)
        with pytest.raises(ValueError, match="holds a replay=tokens buffer; this run asks for replay=images"):
            images.maybe_resume()
        with pytest.raises(ValueError, match=r"replay='pixels'; expected one of \['images', 'tokens'\]"):
            DAgger(policy, dataset, cfg, TrainConfig(), run_dir=tmp_path, task="PickCube", evaluate=None, replay="pixels")

    def test_no_frames_per_round_trains_on_the_demos_alone(self, dataset, tmp_path):
        """``frames_per_round=0``: the control for continued training (same rounds, steps and records, no collector)."""
        cfg = CorrectionConfig(rounds=2, frames_per_round=0, steps_per_round=2, eval_episodes=0, capacity=100)
        dagger = DAgger(smoke_policy(dataset), dataset, cfg, TrainConfig(batch_size=4, log_every=1), run_dir=tmp_path,
                        task="PickCube", evaluate=None)
        rounds = dagger.run()
        assert [(r["round"], r["collected"], r["buffer_corrections"], r["step"]) for r in rounds] == [(1, 0, 0, 2), (2, 0, 0, 4)]
        assert len(dagger.replay.corrections) == 0 and dagger.trainer.step == 4
        cfg3 = CorrectionConfig(rounds=3, frames_per_round=0, steps_per_round=2, eval_episodes=0, capacity=100)
        again = DAgger(smoke_policy(dataset), dataset, cfg3, TrainConfig(batch_size=4, log_every=1), run_dir=tmp_path,
                       task="PickCube", evaluate=None)
        assert again.maybe_resume() and again.round == 2 and len(again.replay.corrections) == 0  # an empty buffer resumes
        assert [r["round"] for r in again.run()] == [1, 2, 3] and again.trainer.step == 6

    def test_a_moving_average_is_what_rounds_evaluate_and_publish(self, dataset, tmp_path):
        """``ema_decay > 0``: each round's evaluation and ``last/policy`` are the average; the iterate
        trains on, from ``trainer.pt``, after a resume."""
        cfg = CorrectionConfig(rounds=2, frames_per_round=0, steps_per_round=3, eval_episodes=1, capacity=100, ema_decay=0.5)
        evaluated = []

        def evaluate(policy, episodes):
            evaluated.append({n: p.detach().clone() for n, p in policy.model.named_parameters()})
            return {"success_rate": 0.0, "subgoal_rates": {}}

        train = TrainConfig(batch_size=4, log_every=1, lr=1e-2, warmup_steps=0)
        dagger = DAgger(smoke_policy(dataset), dataset, cfg, train, run_dir=tmp_path, task="PickCube", evaluate=evaluate)
        start = {n: p.detach().clone() for n, p in dagger.policy.model.named_parameters()}
        dagger.run()
        assert len(evaluated) == 3  # the starting policy, then each round
        assert all(torch.equal(evaluated[0][n], start[n]) for n in start)
        iterate = dict(dagger.policy.model.named_parameters())
        average = dict(dagger.trainer.ema.module.named_parameters())
        name = "action_head.net.1.weight"
        assert torch.equal(evaluated[-1][name], average[name]) and not torch.equal(average[name], iterate[name])
        published = CompressorVLA.from_pretrained(tmp_path / "last" / "policy")
        assert torch.equal(dict(published.named_parameters())[name], average[name])

        cfg3 = replace(cfg, rounds=3)
        again = DAgger(smoke_policy(dataset), dataset, cfg3, train, run_dir=tmp_path, task="PickCube", evaluate=evaluate)
        assert again.maybe_resume() and again.trainer.step == 6
        assert torch.equal(dict(again.policy.model.named_parameters())[name], iterate[name])  # the iterate trains on
        assert torch.equal(dict(again.trainer.ema.module.named_parameters())[name], average[name])
        with pytest.raises(ValueError, match=r"correct.ema_decay=1.0 must be in \[0, 1\)"):
            CorrectionConfig(ema_decay=1.0)

    @pytest.mark.slow  # a DAgger round through TorchRL's DistributedCollector: three simulators
    def test_a_round_collects_through_the_distributed_collector(self, dataset, tmp_path, monkeypatch):
        monkeypatch.setenv("TCP_PORT", str(free_port_pair()))
        cfg = CorrectionConfig(rounds=1, frames_per_round=12, collectors=2, collector="distributed", steps_per_round=2,
                               eval_episodes=0, capacity=100, beta=1.0)
        dagger = DAgger(smoke_policy(dataset), dataset, cfg, TrainConfig(batch_size=4, log_every=1), run_dir=tmp_path,
                        task="PickCube", evaluate=None)
        rounds = dagger.run()
        assert rounds[0]["collected"] == 12 and len(dagger.replay.corrections) == 12 and dagger.trainer.step == 2
        assert rounds[0]["expert_share"] == 1.0  # round 0's beta (here 1) reached the workers
        assert not torch.distributed.is_initialized()  # the collector's group is gone with it

    def test_frames_are_shared_between_processes_and_their_collectors(self, dataset, tmp_path):
        cfg = CorrectionConfig(rounds=1, frames_per_round=12, collectors=2, steps_per_round=1, eval_episodes=0)
        with pytest.raises(ValueError, match=r"frames_per_round=12 must be divisible by correct.collectors=2 x 4 processes = 8"):
            DAgger(smoke_policy(dataset), dataset, cfg, TrainConfig(batch_size=4), run_dir=tmp_path, task="PickCube",
                   evaluate=None, dist=Distributed(rank=0, world_size=4))

    def test_config_errors(self):
        with pytest.raises(ValueError, match="correct.rounds=0 must be >= 1"):
            CorrectionConfig(rounds=0)
        with pytest.raises(ValueError, match=r"correct.frames_per_round=-1 must be >= 0 \(0: train on the demos alone\)"):
            CorrectionConfig(frames_per_round=-1)
        with pytest.raises(ValueError, match=r"correct.beta=2.0 and correct.beta_decay=0.5 must be in \[0, 1\]"):
            CorrectionConfig(beta=2.0)
        with pytest.raises(ValueError, match=r"correct.warmup_steps=5 must be in \[0, rounds x steps_per_round = 4\]"):
            CorrectionConfig(rounds=2, steps_per_round=2, warmup_steps=5)
        with pytest.raises(ValueError, match=r"correct.collector='ray'; expected one of \['local', 'distributed'\]"):
            CorrectionConfig(collector="ray")
        with pytest.raises(ValueError, match=r"correct.launcher='slurm'; expected one of \['mp', 'submitit'\]"):
            CorrectionConfig(collector="distributed", launcher="slurm")
        with pytest.raises(ValueError, match="cannot coexist with torchrun's training group"):
            CorrectionConfig(collector="distributed").check_processes(2, "ddp")
        CorrectionConfig(collector="distributed").check_processes(1, "ddp")  # one process: its workers collect
        if importlib.util.find_spec("submitit") is None:
            with pytest.raises(ModuleNotFoundError, match="pip install submitit"):
                CorrectionConfig(collector="distributed", launcher="submitit")
        with pytest.raises(ValueError, match=r"correct.labels='teacher'; expected one of \['expert', 'self'\]"):
            CorrectionConfig(labels="teacher")
        with pytest.raises(ValueError, match=r"correct.labels=self .* correct.beta must be 0 \(got 0.5\)"):
            CorrectionConfig(labels="self")


class TestSelfImitation:
    def test_rows_are_the_successful_episodes_with_their_own_chunks(self):
        """Two workers' steps: an episode that succeeded, one still running, one that failed, one that succeeded
        having begun in an earlier batch. Only the successes' steps become rows, each step's target the actions
        executed from it on, the chunk padded with the last action past the episode's end."""
        from crl.correction import self_imitation_rows

        T, A = 6, 2
        actions = torch.arange(2 * T * A, dtype=torch.float32).reshape(2, T, A)
        done = torch.tensor([[0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 1]], dtype=torch.bool).unsqueeze(-1)
        success = torch.tensor([[0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 1]], dtype=torch.bool).unsqueeze(-1)
        batch = TensorDict({keys.ACTION_KEY: actions, ("collector", "traj_ids"): torch.tensor([[0, 0, 0, 1, 1, 1], [2, 2, 3, 3, 3, 3]]),
                            ("next", keys.DONE_KEY): done, ("next", keys.SUCCESS_KEY): success,
                            (*keys.IMAGE_KEY, "base_camera"): torch.arange(2 * T).reshape(2, T, 1, 1, 1).expand(2, T, 3, 4, 4).to(torch.uint8),
                            keys.STATE_KEY: torch.arange(2 * T, dtype=torch.float32).reshape(2, T, 1)}, batch_size=[2, T])
        rows = self_imitation_rows(batch, ["base_camera"], chunk_size=3)
        assert rows[keys.STATE_KEY].flatten().tolist() == [0, 1, 2, 8, 9, 10, 11]  # worker 0's steps 0-2, worker 1's 2-5
        a = actions[0]
        torch.testing.assert_close(rows[keys.ACTION_CHUNK_KEY][0], a[[0, 1, 2]])
        torch.testing.assert_close(rows[keys.ACTION_CHUNK_KEY][2], a[[2, 2, 2]])
        assert rows[keys.ACTION_IS_PAD_KEY][:3].tolist() == [[False] * 3, [False, False, True], [False, True, True]]
        torch.testing.assert_close(rows[keys.ACTION_CHUNK_KEY][3], actions[1, [2, 3, 4]])
        assert rows[(*keys.IMAGE_KEY, "base_camera")][:, 0, 0, 0].tolist() == [0, 1, 2, 8, 9, 10, 11]
        assert self_imitation_rows(batch[:, :2], ["base_camera"], chunk_size=3).shape == (0,)  # no success ended in it

    @pytest.mark.slow  # ~40 s: a round's collection through the real collector and env
    def test_a_round_collects_without_the_expert_and_keeps_only_successes(self, dataset, tmp_path):
        """``correct.labels=self``: the env has no expert labels; the smoke policy (random weights) never succeeds on
        PickCube, so the round adds no rows and trains on the demos alone."""
        cfg = CorrectionConfig(rounds=1, frames_per_round=20, steps_per_round=2, eval_episodes=0, capacity=100, labels="self", beta=0.0)
        dagger = DAgger(smoke_policy(dataset), dataset, cfg, TrainConfig(batch_size=4, log_every=1), run_dir=tmp_path, task="PickCube",
                        evaluate=None)
        rounds = dagger.run()
        assert [(r["round"], r["collected"], r["expert_share"]) for r in rounds] == [(1, 0, 0.0)]
        assert len(dagger.replay.corrections) == 0 and dagger.trainer.step == 2


SUITE_TASKS = ("PickBlueCube", "PickRedCube")


@pytest.fixture(scope="module")
def suite_dataset(demo_root):
    """Two colour-suite tasks, one expert demo each, the dataset holding both phrasings of each (as load_demos builds a suite's)."""
    from crl.data.dataset import DemoDatasetSpec, build_demo_dataset, combine_datasets

    parts = []
    for name in SUITE_TASKS:
        cache = build_demo_dataset(DemoDatasetSpec(task=name, num_demos=1, image_size=64, frame_stride=8, source="expert"), demo_root)
        parts.append((load_demo_dataset(cache, chunk_size=8, proprio=get_task(name).proprio), get_task(name).instructions))
    return combine_datasets(parts)


class TestSuiteCorrection:
    @pytest.mark.slow  # ~2 minutes: two colour tasks' demos, then a round over both
    def test_a_round_collects_every_task_under_its_phrasings(self, suite_dataset, tmp_path):
        """Each task collects its share in its own env, episodes taking the task's phrasings in turn, from
        the same seed (the first scene shared by the tasks); every row keeps its instruction id."""
        policy = smoke_policy(suite_dataset)
        cfg = CorrectionConfig(rounds=1, frames_per_round=12, steps_per_round=2, eval_episodes=0, capacity=100)
        dagger = DAgger(policy, suite_dataset, cfg, TrainConfig(batch_size=4, log_every=1), run_dir=tmp_path, task="ColorSuite",
                        tasks=SUITE_TASKS, evaluate=None, env_kwargs={"max_episode_steps": 3})
        rounds = dagger.run()
        assert rounds[0]["collected"] == 12 and dagger.trainer.step == 2
        rows = dagger.replay.corrections.storage[:12]
        told = [suite_dataset.instructions[i] for i in rows[keys.INSTRUCTION_ID_KEY].tolist()]
        (blue_a, blue_b), (red_a, red_b) = (get_task(name).phrasings("train") for name in SUITE_TASKS)
        assert told == [blue_a] * 3 + [blue_b] * 3 + [red_a] * 3 + [red_b] * 3  # 6 steps per task: two 3-step episodes
        frames = rows[(*keys.IMAGE_KEY, "base_camera")]
        assert torch.equal(frames[0], frames[6])  # both collectors start from one seed: one first scene for both tasks
        assert not torch.equal(frames[0], frames[3])  # the next episode, another scene

    @pytest.mark.slow  # two simulator processes, two batches
    def test_collector_processes_keep_each_rows_phrasing(self, suite_dataset):
        """Through TorchRL's MultiSyncCollector too, every batch's rows carry their episode's phrasing (with
        its shared buffers the strings stayed the first batch's)."""
        from crl.correction import make_correction_collector, row_instructions

        policy = smoke_policy(suite_dataset)
        a, b = get_task("PickBlueCube").phrasings("train")
        collector = make_correction_collector("PickBlueCube", policy, ExpertMixer.chunked_actor(policy, ExpertMixer(0.0)),
                                              {"max_episode_steps": 3}, frames_per_batch=8, total_frames=16, collectors=2, seed=0,
                                              instructions=[a, b])
        try:
            batches = list(collector)
        finally:
            collector.shutdown()
        assert [batch.shape for batch in batches] == [(2, 4), (2, 4)]  # [workers, steps]
        for batch, told in zip(batches, ([a, a, a, b], [b, b, a, a])):  # 3-step episodes over two 4-step batches
            assert [row_instructions(batch[worker]) for worker in range(2)] == [told, told]

    def test_a_round_splits_over_the_tasks_as_evenly_as_the_collectors_allow(self):
        """The suite's default round (1,000 frames) over its 6 tasks: the first tasks take one frame more."""
        assert CorrectionConfig(frames_per_round=1000).task_shares(1, 6) == [167] * 4 + [166] * 2
        assert CorrectionConfig(frames_per_round=12).task_shares(1, 2) == [6, 6]
        # 2 processes x 2 collectors: each process's 500 frames in batches of 2, one per collector
        shares = CorrectionConfig(frames_per_round=1000, collectors=2).task_shares(2, 6)
        assert shares == [84] * 4 + [82] * 2 and sum(shares) == 500
        CorrectionConfig(frames_per_round=1000).check_processes(1, "ddp", get_suite("ColorSuite"))  # no longer refused

    @pytest.mark.slow  # ~90 s: two colour tasks' demos built first
    def test_refusals(self, suite_dataset, tmp_path):
        policy = smoke_policy(suite_dataset)
        with pytest.raises(ValueError, match=r"frames_per_round=1 gives some of the 2 tasks no frames: expected at least 2"):
            DAgger(policy, suite_dataset, CorrectionConfig(frames_per_round=1), TrainConfig(batch_size=4), run_dir=tmp_path,
                   task="ColorSuite", tasks=SUITE_TASKS, evaluate=None)
        distributed = CorrectionConfig(frames_per_round=12, collectors=2, collector="distributed")
        with pytest.raises(ValueError, match=r"correct.collector=distributed collects one task, not \['PickBlueCube', 'PickRedCube'\]"):
            DAgger(policy, suite_dataset, distributed, TrainConfig(batch_size=4), run_dir=tmp_path, task="ColorSuite", tasks=SUITE_TASKS,
                   evaluate=None)
        with pytest.raises(ValueError, match="PickBlueCube is collected under the phrasings"):  # the rows travel without their text
            DAgger(policy, suite_dataset, distributed, TrainConfig(batch_size=4), run_dir=tmp_path, task="PickBlueCube", evaluate=None)


def test_the_composed_config_builds_the_rounds_settings():
    """What correct.py builds from configs/correct.yaml: correct.ema_decay follows train.ema_decay unless given."""
    from tests.scripts.test_bc import compose_bc

    assert CorrectionConfig.from_config(compose_bc("train.ema_decay=0.999", name="correct")).ema_decay == 0.999
    assert CorrectionConfig.from_config(compose_bc("train.ema_decay=0.999", "correct.ema_decay=0", name="correct")).ema_decay == 0.0
    cfg = CorrectionConfig.from_config(compose_bc("correct.collector=distributed", "buffer.capacity=5000", "seed=3", name="correct"))
    assert (cfg.collector, cfg.launcher, cfg.capacity, cfg.seed, cfg.slurm) == ("distributed", "mp", 5000, 3, {"timeout_min": 240})


def test_the_round_curve_names_the_seed_block_its_rounds_evaluated(tmp_path):
    """The rounds evaluate the validation block, not the final test block: the axis says which seeds."""
    rounds = [{"round": i, "wall_s": 60.0 * i, "success_rate": 0.5 + 0.1 * i, "eval_seeds": [2_000_000, 2_000_019]} for i in range(3)]
    assert round_success_label(rounds) == "episodes reaching it, seeds 2000000..2000019"
    assert round_success_label([*rounds[:2], {**rounds[2], "eval_seeds": [5, 9]}]) == "episodes reaching it, round evaluation"
    assert round_success_label([{k: v for k, v in r.items() if k != "eval_seeds"} for r in rounds]) == "episodes reaching it, round evaluation"
    plot_rounds([*rounds, {"round": 3, "wall_s": 200.0}], tmp_path / "curve.png")  # a round without an evaluation is skipped
    # the subgoals every evaluated round reports are curves beside success (PegInsertionSide's grasp moves while success stays 0)
    rates = [{"is_peg_grasped": 0.5, "is_peg_pre_inserted": 0.0, "success": 0.0}, {"is_peg_grasped": 0.75, "success": 0.0}]
    graded = [{**r, "subgoal_rates": s} for r, s in zip(rounds, rates)]
    assert round_curves(graded) == {"success": [0.5, 0.6], "is_peg_grasped": [0.5, 0.75]}
    assert round_curves(rounds) == {"success": [0.5, 0.6, 0.7]}
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(tmp_path.glob("*.tmp.png"))


def correct(*overrides, timeout=300):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "correct.py"), "+experiment=smoke", "logger.backend=csv",
                           *overrides], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


class TestCorrectScript:
    @pytest.mark.slow  # ~1 minute: five subprocesses
    def test_refusals_before_any_collection(self, dataset, smoke_cache, demo_root, tmp_path):
        other = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"),
                                   action_dim=8, proprio_dim=20)
        other.save_pretrained(tmp_path / "two_arms")
        common = [f"data.dir={demo_root}", f"checkpoint_dir={tmp_path / 'run'}"]
        result = correct(*common, f"init={tmp_path / 'two_arms'}")
        assert result.returncode != 0 and "is a policy for 8-D actions" in result.stderr and "was it trained on another task?" in result.stderr
        result = correct(*common, "env=PegInsertionSide", "env.control_mode=pd_ee_delta_pos")  # no init=: refused before its BC stage
        assert result.returncode != 0 and ("correct.py env=PegInsertionSide: the PegInsertionSide-v1 expert acts in pd_ee_delta_pose, "
                                           "not control_mode=pd_ee_delta_pos") in result.stderr
        model = load_config_group("model", "cpu")
        sharper = policy_from_config({**model, "vision": {**model["vision"], "image_size": 128, "patch_size": 16}},
                                     load_config_group("compressor", "stc_src"), action_dim=4, proprio_dim=dataset.data[keys.STATE_KEY].shape[-1])
        sharper.save_pretrained(tmp_path / "128px")  # a policy of another frame size: the overrides it needs, named
        result = correct(*common, f"init={tmp_path / '128px'}")
        assert result.returncode != 0 and ("is a policy for 128 px frames; env.image_size=64 (it follows model.vision.image_size): "
                                           "add model.vision.image_size=128 model.vision.patch_size=16") in result.stderr
        result = correct(*common, "replay=frames", f"init={tmp_path / 'two_arms'}")
        assert result.returncode != 0 and "replay='frames'; expected one of ['images', 'tokens']" in result.stderr
        smoke_policy(dataset).save_pretrained(tmp_path / "pick")
        result = correct(*common, "buffer.capacity=5", f"init={tmp_path / 'pick'}")
        assert result.returncode != 0 and f"buffer.capacity=5 must exceed the {len(dataset.data)} demo rows" in result.stderr
        assert not (tmp_path / "run" / "last").exists()


class TestCorrectFromNothing:
    @pytest.mark.slow  # ~4 minutes: the BC smoke stage, then two smoke-size rounds, in one invocation
    def test_without_init_the_bc_stage_runs_first_and_the_rounds_start_from_it(self, smoke_cache, demo_root, tmp_path):
        bc_dir, run = tmp_path / "bc", tmp_path / "run"
        result = correct(f"data.dir={demo_root}", f"bc_dir={bc_dir}", f"checkpoint_dir={run}", "eval.episodes=1")
        assert result.returncode == 0, result.stderr[-3000:]
        assert "no init=: behaviour cloning first" in result.stdout
        bc = json.loads((bc_dir / "results.json").read_text())
        results = json.loads((run / "results.json").read_text())
        assert bc["steps"] == 20 and results["init"] == str(bc_dir / "last" / "policy")
        # +experiment=smoke sizes the rounds too: two of 40 frames and 10 steps
        assert [r["round"] for r in results["rounds"]] == [0, 1, 2] and results["correction_rows"] == 80
        assert results["rounds"][-1]["step"] == 20


class TestCorrectUnderTorchrun:
    @pytest.mark.slow  # ~3 minutes: two gloo processes, each with its simulator and labeller, run twice
    def test_two_processes_collect_a_share_each_and_resume(self, dataset, smoke_cache, demo_root, tmp_path):
        smoke_policy(dataset).save_pretrained(tmp_path / "pick")
        run = tmp_path / "run"
        args = ["scripts/correct.py", "+experiment=smoke", "logger.backend=csv", f"data.dir={demo_root}", f"checkpoint_dir={run}",
                f"init={tmp_path / 'pick'}", "replay=tokens", "correct.frames_per_round=12", "correct.steps_per_round=2",
                "correct.eval_episodes=0", "eval.episodes=1", "optim.batch_size=8"]
        first = torchrun(2, *args, "correct.rounds=2")
        assert first.returncode == 0, first.stderr[-3000:]
        results = json.loads((run / "results.json").read_text())
        assert results["processes"] == 2 and results["correction_rows"] == 24 and len(results["rounds"]) == 2
        assert (run / "token_buffer" / "rank0").is_dir() and (run / "token_buffer" / "rank1").is_dir()  # no shared scratch files
        # each round's 12 rows: 6 from rank 0's simulator, then 6 from rank 1's, another scene from its own seed
        rows = ReplayBuffer(storage=LazyTensorStorage(results["config"]["buffer"]["capacity"] - results["demo_rows"]))
        rows.loads(run / "last" / "corrections")
        tokens = rows.storage[:24][keys.VISUAL_TOKENS_KEY]
        assert not torch.allclose(tokens[0], tokens[6]) and not torch.allclose(tokens[12], tokens[18])

        again = torchrun(2, *args, "correct.rounds=3")
        assert again.returncode == 0, again.stderr[-3000:]
        assert "resumed after round 2 with 24 correction rows" in again.stdout
        assert json.loads((run / "results.json").read_text())["correction_rows"] == 36


class TestCorrectionBenchmark:
    @pytest.mark.slow  # ~8 minutes: a smoke BC run, one token-replay round, the demos-only control, BC alone for as long, fine-tuning
    def test_arms_run_read_back_and_bc_longer_matches_the_correction_time(self, smoke_cache, demo_root, tmp_path):
        args = [sys.executable, str(ROOT / "benchmarks" / "correction.py"), "--env", "PickCube", "--bc", str(tmp_path / "bc"),
                "--arms", "tokens", "bc_continued", "bc_longer", "finetune", "--finetune-steps", "40",
                "--rounds", "1", "--frames-per-round", "12", "--steps-per-round", "5",
                "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"),
                "--round-episodes", "0", "--set", "+experiment=smoke", f"data.dir={demo_root}"]
        first = subprocess.run(args, capture_output=True, text=True, timeout=900, cwd=ROOT)
        assert first.returncode == 0, first.stderr[-3000:]
        out = json.loads((tmp_path / "out.json").read_text())
        rows = {r["arm"]: r for r in out["rows"]}
        assert list(rows) == ["bc", "tokens", "bc_continued", "bc_longer", "finetune"]
        assert rows["finetune"]["env_steps"] == 40 and rows["finetune"]["algo"] == "sac" and rows["finetune"]["added_wall_s"] > 0
        assert rows["tokens"]["replay"] == "tokens" and rows["tokens"]["correction_rows"] == 12
        # the control: the same rounds and steps, no correction rows
        assert rows["bc_continued"]["correction_rows"] == 0 and rows["bc_continued"]["steps"] == rows["tokens"]["steps"] == 5
        assert {r["eval_seeds"] == rows["bc"]["eval_seeds"] for r in rows.values()} == {True}  # the same seeds
        # the correction's time on a quiet machine: its collection and evaluations as measured, its 5 training
        # steps at its logged rate (one log: train.log_every=5)
        rounds = rows["tokens"]["rounds"]
        rate = float((tmp_path / "runs").glob("PickCube-*/tokens/csv/*/scalars/steps_per_s.csv").__next__().read_text().split(",")[1])
        budget = sum(r["collect_s"] + r["eval_s"] for r in rounds) + 5 / rate
        assert rows["tokens"]["correction_budget_s"] == pytest.approx(budget)
        extra = round(budget * rows["bc"]["train_steps_per_s"])
        assert rows["bc_longer"]["steps"] == rows["bc"]["steps"] + extra and extra > 0
        assert "| tokens |" in (tmp_path / "out.md").read_text()
        # each arm's curve beside the results: the rounds of the correction arms, the BC runs' training
        assert {p.name for p in tmp_path.glob("out-*.png")} == {"out-bc-training_curve.png", "out-tokens-curve.png",
                                                                 "out-bc_continued-curve.png", "out-bc_longer-training_curve.png",
                                                                 "out-finetune-training_curve.png", "out-finetune-finetune_curve.png"}
        assert (tmp_path / "out.png").stat().st_size > 1000  # success against the wall minutes each arm added

        again = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert again.returncode == 0 and again.stdout.count("finished earlier") == 5  # every arm read, none retrained

        # a correct.py run made elsewhere (e.g. from nothing) read as its arm, and refused for another budget
        tokens_run = next((tmp_path / "runs").glob("PickCube-*/tokens"))
        read = [*args[:args.index("--arms")], "--arms", "tokens", "--corrected", str(tokens_run), *args[args.index("--rounds"):]]
        read[read.index("--runs") + 1], read[read.index("--out") + 1] = str(tmp_path / "elsewhere"), str(tmp_path / "read")
        result = subprocess.run(read, capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert result.returncode == 0 and f"tokens: read from {tokens_run}" in result.stdout, result.stderr[-3000:]
        assert [r["arm"] for r in json.loads((tmp_path / "read.json").read_text())["rows"]] == ["bc", "tokens"]
        other = [*read[:read.index("--rounds")], "--rounds", "2", *read[read.index("--rounds") + 2:]]
        refused = subprocess.run(other, capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert refused.returncode != 0 and "differs from this budget (found, expected): {'rounds': (1, 2)}" in refused.stderr
        assert "[correction]" not in refused.stdout  # refused before any arm was read or run
