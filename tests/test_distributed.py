"""Devices, precision, optimizer groups and data parallelism (torchrun, gloo) on this machine."""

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

from crl import keys
from crl.distributed import Distributed, resolve_device
from crl.modules.factory import load_config_group, policy_from_config
from crl.modules.vla import CompressorVLA
from crl.training import parameter_groups
from crl.training.loop import checkpoint_fingerprint
from tests.training.test_loop import make_trainer

ROOT = Path(__file__).resolve().parents[1]
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine"))]


def torchrun(nproc: int, *args, timeout: int = 600, **kwargs) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", "--standalone", *map(str, args)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env, **kwargs)


class TestDevice:
    def test_auto_is_the_gpu_where_there_is_one(self):
        assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
        assert resolve_device("cpu") == torch.device("cpu")

    def test_bad_devices(self):
        with pytest.raises(ValueError, match=r"device='meta': crl trains on cpu or cuda"):
            resolve_device("meta")
        with pytest.raises(ValueError, match=r"device='gpu0' is not a device; expected cpu, cuda, cuda:N or auto"):
            resolve_device("gpu0")
        if not torch.cuda.is_available():
            with pytest.raises(ValueError, match=r"device='cuda': no CUDA device is visible here"):
                resolve_device("cuda")

    @pytest.mark.parametrize("device", DEVICES)
    def test_a_training_step_on_the_device(self, smoke_cache, tmp_path, device):
        """The same path on every device: policy, batches and loss on it; weights change; the actor
        runs an env observation (on the CPU) there and returns a finite action."""
        trainer = make_trainer(smoke_cache, tmp_path, device=device)
        before = [p.detach().clone() for p in trainer.policy.parameters()]
        loss = trainer.train_step()["loss_bc"]
        assert torch.isfinite(torch.tensor(loss))
        assert all(p.device.type == device for p in trainer.policy.parameters())
        assert any(not torch.equal(a, b) for a, b in zip(before, trainer.policy.parameters()))
        row = trainer.dataset.data[:1].cpu()
        row.set_non_tensor(keys.INSTRUCTION_KEY, trainer.dataset.instruction)
        with torch.no_grad():
            action = trainer.policy.eval()(row)[keys.ACTION_KEY]
        assert action.shape == (1, 4) and torch.isfinite(action).all()

    def test_bf16_autocast_trains_fp32_weights(self, smoke_cache, tmp_path):
        trainer = make_trainer(smoke_cache, tmp_path, precision="bf16")
        losses = [trainer.train_step()["loss_bc"] for _ in range(3)]
        assert all(torch.isfinite(torch.tensor(losses)))
        assert all(p.dtype == torch.float32 for p in trainer.policy.parameters())
        assert all(s["exp_avg"].dtype == torch.float32 for s in trainer.optimizer.state.values())


class TestParameterGroups:
    def test_no_decay_on_biases_norms_queries_and_film(self):
        torch.manual_seed(0)
        model = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src_film"),
                                   action_dim=4, proprio_dim=20).model
        groups = {g["name"]: g for g in parameter_groups(model, lr=5e-4, weight_decay=0.01)}
        assert set(groups) == {"decay", "no_decay"} and groups["no_decay"]["weight_decay"] == 0.0
        ids = {name: {id(p) for p in g["params"]} for name, g in groups.items()}
        trainable = {id(p) for p in model.parameters() if p.requires_grad}
        assert ids["decay"] | ids["no_decay"] == trainable and not ids["decay"] & ids["no_decay"]  # each exactly once
        named = dict(model.named_parameters())
        no_decay = [n for n, p in named.items() if id(p) in ids["no_decay"]]
        assert "action_queries" in no_decay and any(n.endswith("stc.queries") for n in no_decay)
        assert any(".film." in n for n in no_decay) and all(id(named[n]) in ids["no_decay"] for n in named if n.endswith(".bias"))
        assert any("norm" in n for n in no_decay)
        assert all(named[n].ndim >= 2 for n in named if id(named[n]) in ids["decay"])

    def test_a_separate_rate_for_the_backbones(self):
        torch.manual_seed(0)
        model = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"),
                                   action_dim=4, proprio_dim=20).model
        groups = {g["name"]: g for g in parameter_groups(model, lr=5e-4, weight_decay=0.01, backbone_lr=1e-4)}
        assert groups["backbone_decay"]["lr"] == groups["backbone_no_decay"]["lr"] == 1e-4 and groups["decay"]["lr"] == 5e-4
        backbone = {id(p) for p in [*model.language_model.parameters(), *model.vision_tower.backbones.parameters()]}
        assert {id(p) for p in groups["backbone_decay"]["params"]} <= backbone
        assert not {id(p) for p in groups["decay"]["params"]} & backbone

    def test_a_checkpoint_with_other_groups_is_refused_clearly(self, smoke_cache, tmp_path):
        first = make_trainer(smoke_cache, tmp_path)
        first.save_checkpoint()
        with pytest.raises(ValueError, match=r"holds an optimizer with 2 parameter group\(s\); this run has 4"):
            make_trainer(smoke_cache, tmp_path, backbone_lr=1e-4).maybe_resume()


    def test_sharded_checkpoints_need_fsdp_under_torchrun(self, smoke_cache, tmp_path):
        from crl.training import TrainConfig

        with pytest.raises(ValueError, match=r"train.checkpoint_format='dcp'; expected one of \['full', 'sharded'\]"):
            TrainConfig(checkpoint_format="dcp")
        with pytest.raises(ValueError, match=r"needs train.strategy=fsdp under torchrun with 2 or more processes \(here: 1 process\(es\) without fsdp"):
            make_trainer(smoke_cache, tmp_path, strategy="fsdp", checkpoint_format="sharded")


class TestDataParallel:
    @pytest.mark.slow  # ~65 s: two gloo processes (ddp, then fsdp) against one
    def test_two_processes_take_the_one_process_steps(self, smoke_cache, tmp_path):
        """2 ranks x 8 rows = 1 rank x 16 rows: the same global batches (same sampler seed on every rank),
        gradients averaged over the two halves (DDP's all-reduce, or FSDP's reduce-scatter onto each
        rank's shard), on rows without padded steps (the worker's note) so the two halves' mean losses
        average to the whole batch's exactly. What remains is float summation order (one sum of 16 rows
        against two of 8, then gloo's collectives), amplified by 15 AdamW steps: agreement to 1e-3
        relative; a rank training on its own data (or no gradient reduction) departs by several percent
        within a few steps."""
        runs = {}
        for nproc, strategy in ((1, "ddp"), (2, "ddp"), (2, "fsdp")):
            out = tmp_path / f"losses{nproc}{strategy}.json"
            result = torchrun(nproc, "tests/ddp_worker.py", smoke_cache, out, 15, 16, strategy)
            assert result.returncode == 0, result.stderr[-3000:]
            runs[nproc, strategy] = json.loads(out.read_text())
        one = runs[1, "ddp"]
        assert one["losses"][-1] < one["losses"][0]  # it trains: a flat curve would agree trivially
        for strategy in ("ddp", "fsdp"):
            two = runs[2, strategy]
            assert two["world_size"] == 2 and len(two["losses"]) == 15 and two["sharded"] == (strategy == "fsdp")
            assert two["losses"][0] == pytest.approx(one["losses"][0], rel=1e-5), strategy  # same weights, same first batch
            assert two["losses"] == pytest.approx(one["losses"], rel=1e-3), strategy
            assert two["weight_norm"] == pytest.approx(one["weight_norm"], rel=1e-4), strategy

    def test_one_process_splits_nothing(self):
        dist = Distributed()
        assert not dist.enabled and dist.is_main and dist.shard(torch.arange(6)).tolist() == list(range(6))
        two = Distributed(rank=1, world_size=2)
        assert two.shard(torch.arange(6)).tolist() == [3, 4, 5]
        with pytest.raises(ValueError, match=r"optim.batch_size=7 \(the global batch\) must be divisible by the 2 processes"):
            two.check_batch(7)

    @pytest.mark.slow  # ~2 minutes: a torchrun job of scripts/bc.py killed and restarted
    def test_a_killed_rank_and_a_restart_resume_from_the_last_checkpoint(self, smoke_cache, demo_root, tmp_path):
        run = tmp_path / "run"
        args = ["scripts/bc.py", "+experiment=smoke", f"data.dir={demo_root}", f"checkpoint_dir={run}", "logger.backend=csv",
                "train.checkpoint_every=5", "train.eval_episodes=0", "optim.batch_size=8"]
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone", *args, "train.steps=400"]
        job = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, start_new_session=True)
        try:
            deadline = time.time() + 300
            while not (run / "last" / "trainer.pt").is_file() and time.time() < deadline and job.poll() is None:
                time.sleep(1)
            assert (run / "last" / "trainer.pt").is_file(), job.stdout.read()[-3000:] if job.poll() is not None else "no checkpoint"
            ranks = subprocess.run(["pgrep", "-f", "-P", str(job.pid), "scripts/bc.py"], capture_output=True, text=True).stdout.split()
            assert len(ranks) == 2, ranks
            os.kill(int(ranks[-1]), signal.SIGKILL)  # one rank dies mid-run
            job.wait(timeout=120)
        finally:
            if job.poll() is None:
                os.killpg(job.pid, signal.SIGKILL)
        assert job.returncode != 0  # torchrun tears the job down
        saved = torch.load(run / "last" / "trainer.pt", weights_only=True)["step"]
        assert 5 <= saved < 400

        fingerprint = checkpoint_fingerprint(run / "last")  # the weights and AdamW moments the restart must load
        again = torchrun(2, *args, f"train.steps={saved + 5}")
        assert again.returncode == 0, again.stderr[-3000:]
        assert f"at step {saved} ({fingerprint})" in again.stdout and "rank 1 of 2" in again.stdout
        results = json.loads((run / "results.json").read_text())
        assert results["steps"] == saved + 5 and results["processes"] == 2
        shutil.rmtree(run, ignore_errors=True)


class TestFullySharded:
    @pytest.mark.slow  # ~2.5 minutes: three torchrun jobs of scripts/bc.py
    def test_bc_py_shards_checkpoints_full_weights_evaluates_and_resumes(self, smoke_cache, demo_root, tmp_path):
        run = tmp_path / "run"
        args = ["scripts/bc.py", "+experiment=smoke", f"data.dir={demo_root}", f"checkpoint_dir={run}", "logger.backend=csv",
                "train.strategy=fsdp", "train.checkpoint_every=5", "train.eval_every=10", "eval.episodes=1", "optim.batch_size=8"]
        first = torchrun(2, *args, "train.steps=10")
        assert first.returncode == 0, first.stderr[-3000:]
        assert "fsdp: 2 transformer blocks and the policy's root sharded over 2 processes" in first.stdout
        assert "[crl.train] step 10: success" in first.stdout  # in-training evaluation of the gathered copy
        results = json.loads((run / "results.json").read_text())
        assert results["strategy"] == "fsdp" and results["processes"] == 2 and results["steps"] == 10
        # the full weights, loadable as any policy: from_pretrained loads strictly, so a rank's shard would be refused
        saved = CompressorVLA.from_pretrained(run / "last" / "policy")
        assert sum(t.numel() for t in saved.state_dict().values()) > 0
        state = torch.load(run / "last" / "trainer.pt", weights_only=True)
        assert state["optimizer_format"] == "names" and any("action_head" in name for name in state["optimizer"]["state"])

        fingerprint = checkpoint_fingerprint(run / "last")  # the full weights and AdamW moments the restart must gather back
        again = torchrun(2, *args, "train.steps=15")
        assert again.returncode == 0, again.stderr[-3000:]
        assert f"at step 10 ({fingerprint})" in again.stdout and json.loads((run / "results.json").read_text())["steps"] == 15

        unsharded = torchrun(2, *[a for a in args if a != "train.strategy=fsdp"], "train.steps=20")
        assert unsharded.returncode != 0 and "was written under train.strategy=fsdp and this run does not shard" in unsharded.stderr

    @pytest.mark.slow  # ~4 minutes: four torchrun jobs of scripts/bc.py, one of 3 processes
    def test_sharded_checkpoints_are_each_ranks_shards_load_whole_and_resume(self, smoke_cache, demo_root, tmp_path):
        run = tmp_path / "run"
        args = ["scripts/bc.py", "+experiment=smoke", f"data.dir={demo_root}", f"checkpoint_dir={run}", "logger.backend=csv",
                "train.strategy=fsdp", "train.checkpoint_format=sharded", "train.checkpoint_every=5", "train.eval_every=10",
                "eval.episodes=1", "optim.batch_size=8"]
        first = torchrun(2, *args, "train.steps=10")
        assert first.returncode == 0, first.stderr[-3000:]
        policy = run / "last" / "policy"
        assert not (policy / "model.safetensors").exists()
        assert len(list((policy / "model.dcp").glob("*.distcp"))) == 2 and len(list((run / "last" / "optimizer.dcp").glob("*.distcp"))) == 2
        state = torch.load(run / "last" / "trainer.pt", weights_only=True)
        assert state["optimizer_format"] == "sharded" and state["optimizer"] is None and state["step"] == 10
        # read whole in this process (no process group), strictly: every weight the config describes
        saved, initial = CompressorVLA.from_pretrained(policy), CompressorVLA.from_pretrained(policy, load_weights=False)
        trained = saved.state_dict()
        assert any(not torch.equal(trained[k], v) for k, v in initial.state_dict().items())
        assert json.loads((run / "results.json").read_text())["steps"] == 10  # rank 0 evaluated the assembled policy

        fingerprint = checkpoint_fingerprint(run / "last")  # the shards' sums, read whole from the DCP files
        again = torchrun(2, *args, "train.steps=15")
        assert again.returncode == 0, again.stderr[-3000:]
        assert f"at step 10 ({fingerprint})" in again.stdout and json.loads((run / "results.json").read_text())["steps"] == 15
        # another number of processes resumes the same shards (DCP reshards them): 3 ranks read 2 ranks' files
        fingerprint = checkpoint_fingerprint(run / "last")
        wider = torchrun(3, *[a for a in args if a != "optim.batch_size=8"], "optim.batch_size=9", "train.steps=20")  # 3 shares of 3
        assert wider.returncode == 0, wider.stderr[-3000:]
        assert f"at step 15 ({fingerprint})" in wider.stdout and json.loads((run / "results.json").read_text())["steps"] == 20
        assert len(list((policy / "model.dcp").glob("*.distcp"))) == 3
        full = torchrun(2, *[a for a in args if a != "train.checkpoint_format=sharded"], "train.steps=20")
        assert full.returncode != 0 and "as shards (train.checkpoint_format=sharded) and this run shards the policy and writes full" in full.stderr
