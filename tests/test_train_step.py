"""benchmarks/train_step.py: one training step of the real loop split into its parts, each with its
counted FLOPs, beside a matmul roofline measured in the same run."""

import json

import pytest

from tests.conftest import SMOKE_DEMOS, load_benchmark


@pytest.fixture(scope="module")
def benchmark():
    return load_benchmark("train_step")


def test_bad_counts_are_refused_before_any_work(benchmark, tmp_path):
    with pytest.raises(ValueError, match="--steps 0, --demos 8, --loop-steps None: expected >= 1"):
        benchmark.main(["--steps", "0", "--output", str(tmp_path / "x.json")])


def test_the_parts_add_up_to_the_step_and_carry_their_flops(benchmark, smoke_cache, demo_root, tmp_path):
    out = tmp_path / "step.json"
    result = benchmark.main(["--steps", "2", "--loop-steps", "2", "--demos", str(SMOKE_DEMOS["num_demos"]), "--frame-stride",
                             str(SMOKE_DEMOS["frame_stride"]), "--data-dir", str(demo_root), "--eval-episodes", "0", "--output", str(out)])
    parts = {row["part"]: row for row in result["parts"]}
    assert {"sample", "prepare", "vision tower", "compressor", "LLM", "head", "backward", "optimizer"} <= set(parts)
    assert result["step_s"] == pytest.approx(sum(row["seconds"] for row in result["parts"]))
    assert all(row["seconds"] >= 0 for row in result["parts"] if row["part"] != "forward, other")
    # the LLM dominates the forward FLOPs of the default model; backward is about twice the forward
    assert parts["LLM"]["flops"] > max(parts[name]["flops"] for name in ("vision tower", "compressor", "head")) > 0
    assert 1.5 < result["backward_gflop"] / result["forward_gflop"] < 2.5
    assert result["roofline"]["peak_gflops_per_s"] > 0 and result["roofline"]["step_over_roofline"] > 1
    assert json.loads(out.read_text())["step_gflop"] == pytest.approx(result["step_gflop"])
    assert out.with_name("step.md").read_text().startswith("# One training step") and out.with_name("step.png").stat().st_size > 1000
