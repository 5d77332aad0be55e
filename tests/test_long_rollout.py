"""benchmarks/long_rollout.py: the memory figures come from a real closed loop that runs across resets."""

import json

import pytest

from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def benchmark():
    return load_benchmark("long_rollout")


@pytest.mark.slow  # ~30 s: two simulator builds; the benchmark itself is the 10,000-step run
def test_samples_every_interval_across_episode_ends(benchmark, tmp_path):
    out = tmp_path / "long_rollout.json"
    result = benchmark.main(["--task", "PushCube", "--steps", "60", "--every", "20", "--output", str(out)])
    assert [s["step"] for s in result["samples"]] == [0, 20, 40, 60]
    assert all(s["rss_mib"] > 100 for s in result["samples"])  # a simulator and a policy live in this process
    assert result["episodes"] >= 1  # PushCube's limit is 50 steps: the loop went through a reset
    assert result["growth_after_warmup"] == pytest.approx(
        (result["samples"][-1]["rss_mib"] - result["samples"][1]["rss_mib"]) / result["samples"][1]["rss_mib"])
    assert json.loads(out.read_text())["within_limit"] == result["within_limit"]


def test_too_few_intervals_refused_before_any_work(benchmark):
    with pytest.raises(ValueError, match="--steps=30 --every=20: need every >= 1 and at least two intervals"):
        benchmark.run("PickCube", 30, 20)
