"""scripts/rollout_eval.py on a tiny checkpoint: JSON fields, real media files, clear errors."""

import json
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest
import torch
from PIL import Image

from crl.modules.factory import load_config_group, policy_from_config

ROOT = Path(__file__).resolve().parents[2]
FIELDS = {"success_rate", "success_at_end", "success", "episodes", "mean_episode_length", "policy_latency_ms", "actions_per_s",
          "visual_tokens", "gflops_per_chunk", "seeds", "checkpoint", "videos", "attention_maps"}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4, proprio_dim=20)
    return policy.save_pretrained(tmp_path_factory.mktemp("run") / "last" / "policy")  # as scripts/bc.py leaves it


def rollout_eval(*overrides):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "rollout_eval.py"), *overrides], capture_output=True,
                          text=True, timeout=600, cwd=ROOT)


def load_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("rollout_eval_script", ROOT / "scripts" / "rollout_eval.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


class TestRolloutEval:
    @pytest.mark.slow  # ~35 s: the script's evaluation and media end to end
    def test_two_episodes_end_to_end_from_a_run_directory(self, checkpoint, tmp_path):
        out = tmp_path / "results.json"
        run_dir = checkpoint.parents[1]  # what bc.py prints and documents; its last policy is evaluated
        result = rollout_eval(f"checkpoint={run_dir}", "env=PickCube", "episodes=2", "seed=1000000", f"output={out}",
                              "videos=1", "attention_steps=[0,5]", "env.max_episode_steps=20")
        assert result.returncode == 0, result.stderr[-3000:]
        report = json.loads(out.read_text())
        assert FIELDS <= set(report)
        assert report["episodes"] == 2 and report["seeds"] == [1000000, 1000001] and report["visual_tokens"] == 32
        assert report["actions_per_s"] == pytest.approx(8 / (report["policy_latency_ms"] / 1e3))
        video = imageio.mimread(report["videos"][0])  # MP4: the human view beside the policy's 64 px view
        assert report["videos"][0].endswith(".mp4") and len(video) > 5
        assert video[0].shape[1] == 512 and video[0].shape[0] % 16 == 0 and video[0].shape[0] > 256 + 3 * 16 and video[0][:, :256].std() > 5 and video[0][:, 256:].std() > 5
        for png in report["attention_maps"]:
            image = Image.open(png)
            assert image.size[0] > 1000 and (Image.open(png).convert("L").getextrema()[1] > 0)  # the frame + 2 instructions
        assert "success_rate" in result.stdout
        assert f"{run_dir} is a run directory: using its last policy" in result.stdout
        assert report["checkpoint"] == str(checkpoint)

    @pytest.mark.slow  # ~35 s: the script's evaluation and media end to end
    def test_no_videos_and_no_maps_write_the_json_alone(self, checkpoint, tmp_path):
        result = rollout_eval(f"checkpoint={checkpoint}", "env=PickCube", "episodes=1", f"output={tmp_path / 'r.json'}", "videos=0",
                              "attention_steps=[]", "env.max_episode_steps=5")
        assert result.returncode == 0, result.stderr[-3000:]
        report = json.loads((tmp_path / "r.json").read_text())
        assert report["videos"] == [] and "attention_maps" not in report and sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
        assert f"wrote {tmp_path / 'r.json'}\n" in result.stdout

    def test_an_unknown_video_format_before_any_simulation(self, checkpoint, tmp_path):
        from hydra import compose, initialize_config_dir

        script = load_script()
        with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
            cfg = compose("rollout_eval", overrides=[f"checkpoint={checkpoint}", "video_format=avi", f"output={tmp_path}/r.json"])
        with pytest.raises(ValueError, match="video_format='avi'; expected 'mp4' or 'gif'"):
            script.main(cfg)
        assert not list(tmp_path.iterdir())

    @pytest.mark.slow  # a subprocess for one refusal
    def test_missing_checkpoint(self, tmp_path):
        result = rollout_eval(f"checkpoint={tmp_path}/nope", "episodes=1")
        assert result.returncode != 0 and f"{tmp_path}/nope holds no policy: expected a policy directory" in result.stderr

    @pytest.mark.slow  # 29 s: trains a policy for another action size first
    def test_action_size_mismatch_names_both(self, tmp_path):
        policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=8, proprio_dim=29)
        path = policy.save_pretrained(tmp_path / "bimanual")
        result = rollout_eval(f"checkpoint={path}", "env=PickCube", "episodes=1")
        assert result.returncode != 0
        assert "predicts 8-D actions" in result.stderr and "PickCube takes 4-D actions" in result.stderr


class TestNewestCheckpoint:
    def test_the_default_is_the_newest_policy_under_runs(self, checkpoint, tmp_path):
        import os
        import shutil

        script = load_script()
        older, newer = tmp_path / "bc" / "a" / "last" / "policy", tmp_path / "correct" / "b" / "last" / "policy"
        for path, mtime in ((older, 1_000_000), (newer, 2_000_000)):
            shutil.copytree(checkpoint, path)
            os.utime(path / "config.json", (mtime, mtime))
        assert script.newest_checkpoint(tmp_path) == newer
        with pytest.raises(FileNotFoundError, match="no checkpoint under"):
            script.newest_checkpoint(tmp_path / "empty")
