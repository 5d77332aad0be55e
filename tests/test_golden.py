"""Golden outputs: a refactor that changes the numbers cannot pass unnoticed.

The smoke behaviour-cloning run (``+experiment=smoke``, every step logged, no evaluation) must
reproduce, to 1e-6, the losses and gradient norms recorded in ``tests/golden/bc_smoke.json``; in the
slow tier, two DAgger rounds through ``scripts/correct.py`` (image and token replay) those of
``tests/golden/dagger_smoke.json``, round records included. The runs are
deterministic on one machine; a change that alters the numbers on purpose (a new default, another
order of random draws) regenerates the files, and says so in its commit:

    python tests/test_golden.py --regenerate          # bc_smoke.json
    python tests/test_golden.py --regenerate-dagger   # dagger_smoke.json (about 5 minutes)
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "bc_smoke.json"
DAGGER_GOLDEN = ROOT / "tests" / "golden" / "dagger_smoke.json"
DAGGER = ["correct.rounds=2", "correct.frames_per_round=40", "correct.steps_per_round=10", "correct.eval_episodes=1", "eval.episodes=2"]
OVERRIDES = ["env=PickCube", "+experiment=smoke", "train.log_every=1", "train.eval_episodes=0", "logger.backend=csv"]


def smoke_history(data_dir: Path, run_dir: Path, overrides: list[str] = ()) -> list[dict]:
    """The smoke run's logged rows, built as scripts/bc.py builds it (without its final evaluation); ``overrides``
    on top of the smoke run's (e.g. another source of the same demos)."""
    from crl import keys
    from crl.modules.factory import policy_from_config
    from crl.pipeline import batch_augment, curriculum_config, load_demos, suite_tasks, train_config
    from crl.training import behaviour_cloning_trainer

    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("bc", [*OVERRIDES, f"data.dir={data_dir}", f"checkpoint_dir={run_dir}", *overrides])
    torch.manual_seed(cfg.seed)
    spec, dataset = load_demos(cfg)
    policy = policy_from_config(cfg.model, cfg.compressor, action_dim=dataset.data[keys.ACTION_CHUNK_KEY].shape[-1],
                                proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], cameras=list(spec.cameras),
                                camera_views=spec.camera_views, proprio=dataset.meta.get("proprio"))
    trainer = behaviour_cloning_trainer(policy, dataset, train_config(cfg), run_dir=run_dir, task=cfg.env.id, tasks=suite_tasks(cfg),
                                        seed=cfg.seed, curriculum=curriculum_config(cfg), augment=batch_augment(cfg))
    trainer.run()
    return [{k: v for k, v in row.items() if k.startswith(("loss_", "grad_norm", "lr")) or k == "step"} for row in trainer.history]


def dagger_records(data_dir: Path, runs: Path) -> dict:
    """The BC smoke run through scripts/bc.py, then two DAgger rounds from it per replay through
    scripts/correct.py: each run's logged training rows, round records and final success."""
    import torch

    def script(name, *overrides):
        done = subprocess.run([sys.executable, str(ROOT / "scripts" / name), "env=PickCube", "+experiment=smoke", f"data.dir={data_dir}",
                               "logger.backend=csv", *overrides], capture_output=True, text=True, timeout=900, cwd=ROOT)
        assert done.returncode == 0, done.stderr[-3000:]

    script("bc.py", f"checkpoint_dir={runs / 'bc'}")
    records = {}
    for replay in ("images", "tokens"):
        run = runs / f"correct-{replay}"
        script("correct.py", f"init={runs / 'bc'}", f"checkpoint_dir={run}", f"replay={replay}", *DAGGER)
        state = torch.load(run / "last" / "trainer.pt", weights_only=True)
        results = json.loads((run / "results.json").read_text())
        records[replay] = {
            "rows": [{k: v for k, v in row.items() if k.startswith(("loss_", "grad_norm", "lr", "state_effect")) or k == "step"}
                     for row in state["history"]],
            "rounds": [{k: r.get(k) for k in ("round", "step", "buffer_corrections", "buffer_demos", "expert_share", "success_rate")}
                       for r in results["rounds"]],
            "success_rate": results["success_rate"]}
    return records


def assert_rows_equal(rows: list[dict], golden: list[dict]) -> None:
    assert [r["step"] for r in rows] == [r["step"] for r in golden]
    for row, expected in zip(rows, golden):
        assert set(row) == set(expected), f"step {row['step']}: logged {sorted(row)}, recorded {sorted(expected)}"
        for name, value in expected.items():
            assert row[name] == pytest.approx(value, abs=1e-6, rel=1e-6), f"step {row['step']}: {name}"


class TestGoldenSmoke:
    def test_the_smoke_run_reproduces_its_recorded_losses(self, smoke_cache, demo_root, tmp_path):
        assert_rows_equal(smoke_history(demo_root, tmp_path / "run"), json.loads(GOLDEN.read_text())["rows"])

    @pytest.mark.slow  # ~5 minutes: the BC smoke script, then two DAgger rounds per replay through scripts/correct.py
    def test_two_dagger_rounds_reproduce_their_recorded_losses_and_rounds(self, smoke_cache, demo_root, tmp_path):
        golden = json.loads(DAGGER_GOLDEN.read_text())["replay"]
        for replay, record in dagger_records(demo_root, tmp_path).items():
            assert_rows_equal(record["rows"], golden[replay]["rows"])
            for got, expected in zip(record["rounds"], golden[replay]["rounds"], strict=True):
                assert got == pytest.approx(expected, abs=1e-6), replay
            assert record["success_rate"] == golden[replay]["success_rate"]


if __name__ == "__main__":  # python tests/test_golden.py --regenerate | --regenerate-dagger
    if sys.argv[1:] not in (["--regenerate"], ["--regenerate-dagger"]):
        sys.exit(__doc__)
    import tempfile

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    path = GOLDEN if sys.argv[1] == "--regenerate" else DAGGER_GOLDEN
    record = json.loads(path.read_text())
    with tempfile.TemporaryDirectory() as tmp:
        if path == GOLDEN:
            record["rows"] = smoke_history(Path(tmp) / "data", Path(tmp) / "run")
        else:
            record["replay"] = dagger_records(Path(tmp) / "data", Path(tmp))
    record["recorded"] = f"regenerated at {commit}"
    path.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {path}")
