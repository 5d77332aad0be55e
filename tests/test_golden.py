"""Golden outputs: a refactor that changes the numbers cannot pass unnoticed.

The smoke behaviour-cloning run (``+experiment=smoke``, every step logged, no evaluation) must
reproduce, to 1e-6, the losses and gradient norms recorded in ``tests/golden/bc_smoke.json``. The run
is deterministic on one machine; a change that alters the numbers on purpose (a new default, another
order of random draws) regenerates the file, and says so in its commit:

    python tests/test_golden.py --regenerate
"""

import json
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "bc_smoke.json"
OVERRIDES = ["env=PickCube", "+experiment=smoke", "train.log_every=1", "train.eval_episodes=0", "logger.backend=csv"]


def smoke_history(data_dir: Path, run_dir: Path) -> list[dict]:
    """The smoke run's logged rows, built as scripts/bc.py builds it (without its final evaluation)."""
    from crl import keys
    from crl.modules.factory import policy_from_config
    from crl.pipeline import batch_augment, curriculum_config, load_demos, suite_tasks, train_config
    from crl.training import behaviour_cloning_trainer

    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("bc", [*OVERRIDES, f"data.dir={data_dir}", f"checkpoint_dir={run_dir}"])
    torch.manual_seed(cfg.seed)
    spec, dataset = load_demos(cfg)
    policy = policy_from_config(cfg.model, cfg.compressor, action_dim=dataset.data[keys.ACTION_CHUNK_KEY].shape[-1],
                                proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], cameras=list(spec.cameras),
                                camera_views=spec.camera_views, proprio=dataset.meta.get("proprio"))
    trainer = behaviour_cloning_trainer(policy, dataset, train_config(cfg), run_dir=run_dir, task=cfg.env.id, tasks=suite_tasks(cfg),
                                        seed=cfg.seed, curriculum=curriculum_config(cfg), augment=batch_augment(cfg))
    trainer.run()
    return [{k: v for k, v in row.items() if k.startswith(("loss_", "grad_norm", "lr")) or k == "step"} for row in trainer.history]


class TestGoldenSmoke:
    def test_the_smoke_run_reproduces_its_recorded_losses(self, smoke_cache, demo_root, tmp_path):
        golden = json.loads(GOLDEN.read_text())["rows"]
        rows = smoke_history(demo_root, tmp_path / "run")
        assert [r["step"] for r in rows] == [r["step"] for r in golden]
        for row, expected in zip(rows, golden):
            assert set(row) == set(expected), f"step {row['step']}: logged {sorted(row)}, recorded {sorted(expected)}"
            for name, value in expected.items():
                assert row[name] == pytest.approx(value, abs=1e-6, rel=1e-6), f"step {row['step']}: {name}"


if __name__ == "__main__":  # python tests/test_golden.py --regenerate
    if sys.argv[1:] != ["--regenerate"]:
        sys.exit(__doc__)
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        rows = smoke_history(Path(tmp) / "data", Path(tmp) / "run")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    record = json.loads(GOLDEN.read_text())
    record.update(recorded=f"regenerated at {commit}", rows=rows)
    GOLDEN.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {GOLDEN} ({len(rows)} rows)")
