"""LeRobot datasets (crl.data.lerobot): read one LeRobot's own code wrote, write crl's demos as one, and train on it.

``tests/fixtures/lerobot/pickcube-smoke`` was written by lerobot 0.4.4 itself (``LeRobotDataset.create / add_frame /
save_episode / finalize``; ``tests/fixtures/lerobot/make_fixture.py``) from the committed smoke cache, so the reader is
tested against the format as LeRobot writes it and the writer's schema is compared with LeRobot's.
"""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from tensordict import TensorDict

from crl import keys
from crl.data.dataset import load_demo_dataset
from crl.data.lerobot import (CRL_META, STEP_ACTIONS, LeRobotFeatures, check_lerobot_dataset, export_lerobot, load_lerobot_dataset,
                              read_lerobot)
from crl.data.lerobot_format import DATA_PATH, read_tasks
from tests.conftest import FIXTURE_DEMOS
from tests.test_golden import GOLDEN, assert_rows_equal, smoke_history

ROOT = Path(__file__).resolve().parents[2]
WRITTEN_BY_LEROBOT = ROOT / "tests" / "fixtures" / "lerobot" / "pickcube-smoke"
CACHE = next(FIXTURE_DEMOS.glob("PickCube-4demos-64px-s8-*"))
PROPRIO = ["qpos", "tcp_pose", "goal_pos"]
CHECK = dict(features=LeRobotFeatures(), cameras=["base_camera"], image_size=64, action_dim=4, proprio=PROPRIO)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    return export_lerobot(CACHE, tmp_path_factory.mktemp("lerobot") / "pickcube")


def copy_of(dataset: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(dataset, tmp_path / dataset.name))


def edit_info(dataset: Path, **changes) -> None:
    info = json.loads((dataset / "meta/info.json").read_text())
    (dataset / "meta/info.json").write_text(json.dumps({**info, **changes}))


class TestReadsWhatLeRobotWrote:
    def test_frames_state_actions_and_task_are_the_cache_frames(self):
        frames, episodes, meta = read_lerobot(WRITTEN_BY_LEROBOT, cameras=["base_camera"], task="PickCube")
        cached = TensorDict.load_memmap(CACHE / "frames")
        cached_actions = TensorDict.load_memmap(CACHE / "episodes")[keys.ACTION_KEY]
        assert torch.equal(frames[keys.IMAGE_KEY, "base_camera"], cached[keys.IMAGE_KEY, "base_camera"])
        assert torch.equal(frames[keys.STATE_KEY], cached[keys.STATE_KEY])
        assert torch.equal(frames["episode"], cached["episode"])
        # one LeRobot row per cached frame, its action the one executed there: a dataset of one row per control step
        for row in range(frames.shape[0]):
            e, step = int(frames["episode"][row]), int(frames["step"][row])
            assert torch.equal(episodes[keys.ACTION_KEY][e, step], cached_actions[e, cached["step"][row]])
        assert meta["instruction"] == json.loads((CACHE / "meta.json").read_text())["instruction"]
        assert [e["path"] for e in meta["state_layout"]][:2] == ["agent/qpos", "agent/qvel"]
        assert meta["lerobot"]["fps"] == 20 and meta["spec"]["frame_stride"] == 1

    def test_its_rows_train_as_rows_of_one_step_each(self):
        rows = load_lerobot_dataset(WRITTEN_BY_LEROBOT, chunk_size=4, proprio=PROPRIO, task="PickCube")
        assert rows.data.shape[0] == 14 and rows.data[keys.ACTION_CHUNK_KEY].shape[1:] == (4, 4)
        assert rows.meta["proprio"] == PROPRIO and rows.meta["task"] == "PickCube"

    def test_check_passes_on_it(self):
        summary = check_lerobot_dataset(WRITTEN_BY_LEROBOT, **CHECK)
        assert summary["episodes"] == 4 and summary["frame_stride"] == 1 and summary["crl"] == {}


class TestExport:
    def test_the_schema_is_lerobots(self, exported):
        """Every column both datasets have is of the type LeRobot writes, with the ``datasets`` feature metadata it writes;
        ``info.json`` has LeRobot's entries; the tasks table reads as LeRobot's does."""
        ours, theirs = (pq.read_schema(d / DATA_PATH.format(chunk_index=0, file_index=0)) for d in (exported, WRITTEN_BY_LEROBOT))
        shared = [n for n in theirs.names]
        assert [n for n in ours.names if n in shared] == shared
        for name in shared:
            assert ours.field(name).type == theirs.field(name).type, name
        hf = lambda schema: json.loads(schema.metadata[b"huggingface"])["info"]["features"]  # noqa: E731
        assert {k: v for k, v in hf(ours).items() if k in shared} == hf(theirs)
        info, lerobot_info = (json.loads((d / "meta/info.json").read_text()) for d in (exported, WRITTEN_BY_LEROBOT))
        assert set(info) == set(lerobot_info)
        assert {k: v for k, v in info["features"].items() if k in lerobot_info["features"]} == lerobot_info["features"]
        assert read_tasks(exported) == read_tasks(WRITTEN_BY_LEROBOT)
        theirs_tasks = pq.read_schema(WRITTEN_BY_LEROBOT / "meta/tasks.parquet")
        assert pq.read_schema(exported / "meta/tasks.parquet").names == theirs_tasks.names
        episode_columns = lambda d: pq.read_schema(d / "meta/episodes/chunk-000/file-000.parquet").names  # noqa: E731
        assert [c for c in episode_columns(WRITTEN_BY_LEROBOT) if not c.startswith("stats/")] == \
            [c for c in episode_columns(exported) if not c.startswith("stats/")]

    def test_statistics_are_the_frames(self, exported):
        stats = json.loads((exported / "meta/stats.json").read_text())
        state = TensorDict.load_memmap(CACHE / "frames")[keys.STATE_KEY].numpy().astype(np.float64)
        np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-5, atol=1e-6)
        assert stats["observation.state"]["count"] == [state.shape[0]]

    def test_reading_it_back_makes_the_caches_rows(self, exported):
        """Every step's action survives the frame stride (``crl.step_actions``), so chunk targets, pad masks, images,
        state and normalisation statistics equal the cache's."""
        back = load_lerobot_dataset(exported, chunk_size=8, proprio=PROPRIO)
        cache = load_demo_dataset(CACHE, chunk_size=8, proprio=PROPRIO)
        assert back.data.shape == cache.data.shape
        for key in cache.data.keys(include_nested=True, leaves_only=True):
            assert torch.equal(back.data[key], cache.data[key]), key
        assert set(back.stats) == set(cache.stats)
        for name in cache.stats:
            for got, expected in zip(back.stats[name], cache.stats[name], strict=True):
                assert torch.equal(got, expected), name
        assert back.instruction == cache.instruction and back.seeds == cache.seeds
        assert back.meta["spec"]["task"] == "PickCube" and json.loads((exported / CRL_META).read_text())["frame_stride"] == 8

    @pytest.mark.slow  # ~15 s, a subprocess; export_lerobot is tested in process above
    def test_the_script(self, tmp_path):
        done = subprocess.run([sys.executable, str(ROOT / "scripts" / "export_dataset.py"), f"cache={CACHE}", f"out={tmp_path / 'out'}"],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert done.returncode == 0, done.stderr[-2000:]
        assert "4 episodes, 14 frames at 2.5 fps" in done.stdout
        again = subprocess.run([sys.executable, str(ROOT / "scripts" / "export_dataset.py"), f"cache={CACHE}", f"out={tmp_path / 'out'}"],
                               capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert again.returncode == 1 and "exists and is not an empty directory" in again.stderr and "Traceback" not in again.stderr

    def test_bad_cache_and_output(self, tmp_path):
        with pytest.raises(FileNotFoundError, match=f"cache={tmp_path} is not a crl demo cache"):
            export_lerobot(tmp_path, tmp_path / "out")
        (tmp_path / "full").mkdir()
        (tmp_path / "full" / "x").write_text("keep me")
        with pytest.raises(FileExistsError, match="exists and is not an empty directory"):
            export_lerobot(CACHE, tmp_path / "full")
        assert (tmp_path / "full" / "x").read_text() == "keep me"
        with pytest.raises(ValueError, match="fps=-1 must be positive"):
            export_lerobot(CACHE, tmp_path / "neg", fps=-1)
        assert not (tmp_path / "neg").exists()


class TestTraining:
    @pytest.mark.slow  # ~30 s; the rows it trains on are checked bit for bit in the fast tier (TestExport)
    def test_the_smoke_run_from_the_export_reproduces_the_caches_losses(self, exported, tmp_path):
        """``bc.py data.source=lerobot data.path=<export>`` trains exactly as from the cache: the golden smoke losses,
        to 1e-6 (tests/test_golden.py trains the same run from the cache)."""
        rows = smoke_history(tmp_path / "data", tmp_path / "run", overrides=["data.source=lerobot", f"data.path={exported}"])
        assert_rows_equal(rows, json.loads(GOLDEN.read_text())["rows"])
        assert not (tmp_path / "data").exists()  # nothing planned or cached


class TestBadDatasets:
    """Each refused before training (``check_config`` runs it), naming what is missing or wrong."""

    @pytest.mark.parametrize("changes,message", [
        (dict(cameras=["hand_camera"]), "has no feature observation.images.hand_camera (camera hand_camera)"),
        (dict(features=LeRobotFeatures(state="observation.joints")), "has no feature observation.joints (data.lerobot.state)"),
        (dict(action_dim=7), "action has 4 numbers per action; the task acts with 7"),
        (dict(image_size=128), "holds [64, 64, 3] images; the policy reads 128 px"),
        (dict(proprio=["qpos", "obj_pose"]), "observation.state lacks the policy's state entries"),
        (dict(num_demos=5), "data.num_demos=5, but data.path="),
    ])
    def test_what_the_run_needs_is_missing(self, changes, message):
        with pytest.raises(ValueError, match=re.escape(message)):
            check_lerobot_dataset(WRITTEN_BY_LEROBOT, **{**CHECK, **changes})

    def test_a_truncated_data_file(self, exported, tmp_path):
        dataset = copy_of(exported, tmp_path)
        data = dataset / DATA_PATH.format(chunk_index=0, file_index=0)
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
        with pytest.raises(ValueError, match=re.escape(f"{data} does not read as parquet") + ".*truncated or corrupt"):
            check_lerobot_dataset(dataset, **CHECK)

    def test_a_missing_data_file_and_a_frame_count_that_differs(self, exported, tmp_path):
        dataset = copy_of(exported, tmp_path)
        edit_info(dataset, total_frames=15)
        with pytest.raises(ValueError, match="the data files hold 14 frames, meta/info.json says 15"):
            check_lerobot_dataset(dataset, **CHECK)
        shutil.rmtree(dataset / "data")
        with pytest.raises(FileNotFoundError, match="no data files in"):
            check_lerobot_dataset(dataset, **CHECK)

    def test_another_format_version_and_a_corrupt_info(self, exported, tmp_path):
        dataset = copy_of(exported, tmp_path)
        edit_info(dataset, codebase_version="v2.1")
        with pytest.raises(ValueError, match="codebase_version='v2.1'.*crl reads LeRobot's v3.0 format.*convert_dataset_v21_to_v30"):
            check_lerobot_dataset(dataset, **CHECK)
        (dataset / "meta/info.json").write_text('{"codebase_version": "v3.0", "feat')
        with pytest.raises(ValueError, match="is not valid JSON"):
            check_lerobot_dataset(dataset, **CHECK)
        with pytest.raises(FileNotFoundError, match="is not a directory; expected a LeRobot dataset directory"):
            check_lerobot_dataset(tmp_path / "nothing", **CHECK)

    def test_a_corrupt_page_of_crls_export(self, exported, tmp_path):
        """crl's export writes page checksums, so a flipped byte inside the state's pages is refused, not read as other numbers."""
        dataset = copy_of(exported, tmp_path)
        data = dataset / DATA_PATH.format(chunk_index=0, file_index=0)
        raw = bytearray(data.read_bytes())
        state = pq.read_table(data).column("observation.state").combine_chunks().flatten().to_numpy()
        at = bytes(raw).find(state[:4].tobytes())
        assert at > 0  # the state's first values, stored plain
        raw[at] ^= 0xFF
        data.write_bytes(bytes(raw))
        with pytest.raises(ValueError, match="does not read as parquet"):
            read_lerobot(dataset)

    def test_settings_other_than_the_exports(self, exported):
        with pytest.raises(ValueError, match=re.escape("was exported from demos with control_mode=pd_ee_delta_pos; this run has "
                                                       "control_mode=pd_ee_delta_pose")):
            check_lerobot_dataset(exported, **CHECK, recorded_as={"task": "PickCube", "control_mode": "pd_ee_delta_pose"})
        assert STEP_ACTIONS in json.loads((exported / "meta/info.json").read_text())["features"]

    @pytest.mark.slow  # ~9 s, a subprocess; check_config's callback refusing before Hydra writes: tests/scripts/test_bc.py
    def test_bc_refuses_before_writing(self, tmp_path):
        """Through scripts/bc.py: refused in the Hydra callback, before ``checkpoint_dir/hydra`` or any demo."""
        run = tmp_path / "run"
        done = subprocess.run([sys.executable, str(ROOT / "scripts" / "bc.py"), "+experiment=smoke", "data.source=lerobot",
                               f"data.path={WRITTEN_BY_LEROBOT}", "model.vision.image_size=128", "env.image_size=128",
                               f"checkpoint_dir={run}", f"data.dir={tmp_path / 'data'}"],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert done.returncode != 0 and "holds [64, 64, 3] images; the policy reads 128 px" in done.stderr, done.stderr[-2000:]
        assert "Traceback" not in done.stderr and not run.exists() and not (tmp_path / "data").exists()
