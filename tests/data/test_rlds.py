"""RLDS / Open X-Embodiment datasets (crl.data.rlds): read one TensorFlow Datasets wrote, check it, and train on it.

``tests/fixtures/rlds/pickcube_smoke/1.0.0`` was written by tensorflow-datasets 4.9.10 itself (a ``GeneratorBasedBuilder``
with RLDS's features, ``download_and_prepare``; ``tests/fixtures/rlds/make_fixture.py``) from the committed smoke cache,
one step per cached frame, as ``tests/fixtures/lerobot/pickcube-smoke`` was written by lerobot: the two hold the same
demos, so their rows compare one for one.
"""

import io
import json
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from tfrecord import example_pb2
from tfrecord.reader import tfrecord_iterator
from tfrecord.writer import TFRecordWriter

from crl import keys
from crl.data.lerobot import load_lerobot_dataset
from crl.data.rlds import RLDSFeatures, check_rlds_dataset, load_rlds_dataset, read_rlds, tfrecords
from tests.conftest import FIXTURE_DEMOS
from tests.test_golden import assert_rows_equal, smoke_history

ROOT = Path(__file__).resolve().parents[2]
WRITTEN_BY_TFDS = ROOT / "tests" / "fixtures" / "rlds" / "pickcube_smoke" / "1.0.0"
SHARD = "pickcube_smoke-train.tfrecord-00000-of-00001"
WRITTEN_BY_LEROBOT = ROOT / "tests" / "fixtures" / "lerobot" / "pickcube-smoke"
CACHE = next(FIXTURE_DEMOS.glob("PickCube-4demos-64px-s8-*"))
ENTRIES = ["qpos", "qvel", "is_grasped", "tcp_pose", "goal_pos"]  # the cache's state layout, a feature each in the fixture
FEATURES = RLDSFeatures(state=[f"observation/{e}" for e in ENTRIES])
PROPRIO = ["qpos", "is_grasped", "tcp_pose", "goal_pos"]  # PickCube's
CHECK = dict(features=FEATURES, cameras=["base_camera"], image_size=64, action_dim=4, proprio=PROPRIO)
OVERRIDES = ["data.source=rlds", f"data.path={WRITTEN_BY_TFDS}", f"data.rlds.state=[{','.join(FEATURES.state)}]"]


def copy_of(tmp_path: Path) -> Path:
    return Path(shutil.copytree(WRITTEN_BY_TFDS, tmp_path / "1.0.0"))


def rewrite(dataset: Path, edit) -> None:
    """The shard's episodes re-framed after ``edit(number, example)`` changes each (TFRecord's framing, the tfrecord
    package's checksum)."""
    shard = dataset / SHARD
    examples = []
    for record in tfrecord_iterator(str(shard)):
        examples.append(example_pb2.Example())
        examples[-1].ParseFromString(bytes(record))
    with shard.open("wb") as file:
        for number, example in enumerate(examples):
            edit(number, example)
            data = example.SerializeToString()
            length = struct.pack("<Q", len(data))
            file.write(length + TFRecordWriter.masked_crc(length) + data + TFRecordWriter.masked_crc(data))


class TestReadsWhatTFDSWrote:
    def test_frames_state_actions_and_instruction_are_the_cache_frames(self):
        frames, episodes, meta = read_rlds(WRITTEN_BY_TFDS, FEATURES, cameras=["base_camera"], task="PickCube")
        cached = TensorDict.load_memmap(CACHE / "frames")
        cached_actions = TensorDict.load_memmap(CACHE / "episodes")[keys.ACTION_KEY]
        assert torch.equal(frames[keys.IMAGE_KEY, "base_camera"], cached[keys.IMAGE_KEY, "base_camera"])  # PNG: bit for bit
        assert torch.equal(frames[keys.STATE_KEY], cached[keys.STATE_KEY])  # the five entries' features, concatenated
        assert torch.equal(frames["episode"], cached["episode"])
        for row in range(frames.shape[0]):  # one step per cached frame, its action the one executed there
            e, step = int(frames["episode"][row]), int(frames["step"][row])
            assert torch.equal(episodes[keys.ACTION_KEY][e, step], cached_actions[e, cached["step"][row]])
        assert meta["instructions"] == [json.loads((CACHE / "meta.json").read_text())["instruction"]]
        assert [e["path"] for e in meta["state_layout"]] == [f"observation/{e}" for e in ENTRIES]
        assert meta["spec"] == {"task": "PickCube", "frame_stride": 1} and meta["rlds"]["name"] == "pickcube_smoke"

    def test_its_rows_are_the_rows_of_what_lerobot_wrote(self):
        """Two writers of the same demos (TFDS here, lerobot there): the same rows, chunk targets and statistics."""
        rows = load_rlds_dataset(WRITTEN_BY_TFDS, chunk_size=4, features=FEATURES, cameras=["base_camera"], task="PickCube",
                                 proprio=PROPRIO)
        lerobot = load_lerobot_dataset(WRITTEN_BY_LEROBOT, chunk_size=4, proprio=PROPRIO, task="PickCube")
        assert rows.data.shape == (14,) and rows.data[keys.ACTION_CHUNK_KEY].shape[1:] == (4, 4)
        for key in lerobot.data.keys(include_nested=True, leaves_only=True):
            assert torch.equal(rows.data[key], lerobot.data[key]), key
        for name in lerobot.stats:
            assert torch.equal(rows.stats[name], lerobot.stats[name]), name
        assert rows.meta["state_columns"] == lerobot.meta["state_columns"] and rows.instructions == lerobot.instructions

    def test_num_demos_reads_the_first_episodes(self):
        rows = load_rlds_dataset(WRITTEN_BY_TFDS, chunk_size=4, features=FEATURES, cameras=["base_camera"], task="PickCube",
                                 proprio=PROPRIO, num_demos=2)
        assert rows.data.shape == (8,) and rows.meta["num_demos"] == 2

    def test_the_records_are_the_tfrecord_packages(self):
        """Read with their CRCs checked, the records are the ones the tfrecord package's reader frames."""
        assert list(tfrecords(WRITTEN_BY_TFDS / SHARD)) == [bytes(r) for r in tfrecord_iterator(str(WRITTEN_BY_TFDS / SHARD))]

    def test_jpeg_frames(self, tmp_path):
        """Open X-Embodiment's datasets mostly store JPEG: the same frames as JPEG read back within JPEG's error."""
        dataset = copy_of(tmp_path)

        def as_jpeg(number, example):
            frames = example.features.feature["steps/observation/image"].bytes_list.value
            for i, png in enumerate(list(frames)):
                out = io.BytesIO()
                Image.open(io.BytesIO(png)).save(out, format="JPEG", quality=95)
                frames[i] = out.getvalue()

        rewrite(dataset, as_jpeg)
        features = json.loads((dataset / "features.json").read_text())
        image = features["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"]["observation"]
        image["featuresDict"]["features"]["image"]["image"]["encodingFormat"] = "jpeg"
        (dataset / "features.json").write_text(json.dumps(features))
        frames, _, _ = read_rlds(dataset, FEATURES, cameras=["base_camera"], task="PickCube")
        cached = TensorDict.load_memmap(CACHE / "frames")[keys.IMAGE_KEY, "base_camera"]
        assert frames[keys.IMAGE_KEY, "base_camera"].shape == cached.shape
        assert (frames[keys.IMAGE_KEY, "base_camera"].float() - cached.float()).abs().mean() < 8  # of 255 (4.2 here)

    def test_check_passes_on_it(self):
        summary = check_rlds_dataset(WRITTEN_BY_TFDS, **CHECK)
        assert summary["episodes"] == 4 and summary["frame_stride"] == 1
        assert summary["features"]["observation/image"] == {"kind": "image", "dtype": "uint8", "shape": [64, 64, 3], "format": "png"}

    def test_without_an_instruction_feature_the_tasks_instruction(self):
        frames, _, meta = read_rlds(WRITTEN_BY_TFDS, RLDSFeatures(state=FEATURES.state, instruction=None), cameras=["base_camera"],
                                    task="PickCube")
        assert meta["instructions"] == ["pick up the red cube and move it to the goal"]
        assert frames[keys.INSTRUCTION_ID_KEY].eq(0).all()


class TestTraining:
    def test_bc_check_config_accepts_it(self):
        """``bc.py data.source=rlds`` passes check_config, its spec the dataset's: 4 demos, a frame per step."""
        from crl.pipeline import check_config, demo_spec

        with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
            cfg = compose("bc", ["env=PickCube", "+experiment=smoke", *OVERRIDES])
        check_config(cfg)
        spec = demo_spec(cfg)
        assert spec.source == "rlds" and spec.num_demos == 4 and spec.frame_stride == 1

    def test_load_demos_reads_the_same_rows_from_either_format(self):
        """What ``bc.py`` trains on (``crl.pipeline.load_demos``, through ``crl.data.sources``): the same rows from
        the dataset TFDS wrote and from the one lerobot wrote (the task's proprio entries selected)."""
        from crl.pipeline import load_demos

        loaded = []
        for overrides in (OVERRIDES, ["data.source=lerobot", f"data.path={WRITTEN_BY_LEROBOT}"]):
            with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
                loaded.append(load_demos(compose("bc", ["env=PickCube", "+experiment=smoke", *overrides]))[1].data)
        rlds, lerobot = loaded
        assert rlds.shape[0] == 14 and rlds[keys.STATE_KEY].shape[-1] == 20
        for key in (keys.STATE_KEY, keys.ACTION_CHUNK_KEY, (*keys.IMAGE_KEY, "base_camera")):
            torch.testing.assert_close(rlds[key], lerobot[key], rtol=0, atol=0)

    @pytest.mark.slow  # two smoke runs: 210 s on 2 busy CPU cores
    def test_the_smoke_run_from_it_is_the_run_from_what_lerobot_wrote(self, tmp_path):
        """The same demos, written by TFDS and by lerobot, train the smoke run to the same losses (to 1e-6)."""
        rlds = smoke_history(tmp_path / "data", tmp_path / "rlds", overrides=OVERRIDES)
        lerobot = smoke_history(tmp_path / "data", tmp_path / "lerobot",
                                overrides=["data.source=lerobot", f"data.path={WRITTEN_BY_LEROBOT}"])
        assert len(rlds) == 20
        assert_rows_equal(rlds, lerobot)
        assert not (tmp_path / "data").exists()  # nothing planned or cached


class TestBadDatasets:
    """Each refused before training (``check_config`` runs it), naming what is missing or wrong."""

    @pytest.mark.parametrize("changes,message", [
        (dict(cameras=["hand_camera"]), "has no step feature observation/hand_camera (camera hand_camera)"),
        (dict(features=RLDSFeatures(state=["observation/joints"])), "has no step feature observation/joints (data.rlds.state[0])"),
        (dict(features=RLDSFeatures(state=FEATURES.state, action="actions")), "has no step feature actions (data.rlds.action)"),
        (dict(features=RLDSFeatures(state=FEATURES.state, instruction="observation/natural_language_instruction")),
         "has no step feature observation/natural_language_instruction (data.rlds.instruction)"),
        (dict(features=RLDSFeatures(state=FEATURES.state, cameras={"base_camera": "observation/qpos"})),
         "observation/qpos (camera base_camera) is a tensor feature; crl reads Image features"),
        (dict(features=RLDSFeatures(state=["observation/image"])), "observation/image (state) is image"),
        (dict(action_dim=7), "action has 4 numbers per action; the task acts with 7"),
        (dict(image_size=128), "observation/image holds [64, 64, 3] images; the policy reads 128 px"),
        (dict(features=RLDSFeatures()), "data.rlds.state=['observation/state'] holds the state entries ['state']; the policy "
                                        "reads ['qpos', 'is_grasped', 'tcp_pose', 'goal_pos']"),
        (dict(num_demos=5), "data.num_demos=5, but data.path="),
        (dict(features=RLDSFeatures(state=FEATURES.state, split="validation")), "has no split 'validation' (data.rlds.split); it has ['train']"),
    ])
    def test_what_the_run_needs_is_missing(self, changes, message):
        with pytest.raises(ValueError, match=re.escape(message)):
            check_rlds_dataset(WRITTEN_BY_TFDS, **{**CHECK, **changes})

    @pytest.mark.parametrize("damage,message", [
        (lambda raw: raw[: len(raw) // 2], "ends inside record"),
        (lambda raw: raw[:-2], "ends inside record 3 (truncated?)"),
        (lambda raw: raw[:5000] + bytes([raw[5000] ^ 0xFF]) + raw[5001:], "record 0 fails its CRC (corrupt)"),
        (lambda raw: bytes([raw[0] ^ 0x01]) + raw[1:], "record 0's length fails its CRC"),
    ], ids=["cut in half", "cut short", "a byte flipped", "a length flipped"])
    def test_a_truncated_or_corrupt_shard(self, tmp_path, damage, message):
        dataset = copy_of(tmp_path)
        shard = dataset / SHARD
        shard.write_bytes(damage(shard.read_bytes()))
        with pytest.raises(ValueError, match=re.escape(f"{shard}") + ".*" + re.escape(message)):
            check_rlds_dataset(dataset, **CHECK)

    def test_missing_shards_and_an_episode_count_that_differs(self, tmp_path):
        dataset = copy_of(tmp_path)
        info = json.loads((dataset / "dataset_info.json").read_text())
        info["splits"][0]["shardLengths"] = ["5"]
        (dataset / "dataset_info.json").write_text(json.dumps(info))
        with pytest.raises(ValueError, match=f"{SHARD} holds 4 episodes, dataset_info.json says 5"):
            check_rlds_dataset(dataset, **CHECK)
        info["splits"][0]["shardLengths"] = ["4", "1"]
        (dataset / "dataset_info.json").write_text(json.dumps(info))
        with pytest.raises(FileNotFoundError, match=re.escape("shards ['pickcube_smoke-train.tfrecord-00000-of-00002', "
                                                              "'pickcube_smoke-train.tfrecord-00001-of-00002'] missing")):
            check_rlds_dataset(dataset, **CHECK)
        (dataset / SHARD).unlink()
        with pytest.raises(FileNotFoundError, match="no shards found of split 'train'"):
            check_rlds_dataset(dataset, **CHECK)

    def test_not_a_tfds_directory_and_corrupt_metadata(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="is not a directory; expected an RLDS"):
            check_rlds_dataset(tmp_path / "nothing", **CHECK)
        with pytest.raises(FileNotFoundError, match=re.escape("no dataset_info.json in") + ".*" +
                           re.escape("it holds the TFDS dataset versions ['1.0.0']: point data.path at one")):
            check_rlds_dataset(WRITTEN_BY_TFDS.parent, **CHECK)
        dataset = copy_of(tmp_path)
        (dataset / "features.json").write_text('{"featuresDict": {"feat')
        with pytest.raises(ValueError, match="features.json is not valid JSON"):
            check_rlds_dataset(dataset, **CHECK)
        (dataset / "features.json").write_text(json.dumps({"featuresDict": {"features": {"image": {"image": {}}}}}))
        with pytest.raises(ValueError, match="has no 'steps' sequence of step features; it has \\['image'\\]: not an RLDS dataset"):
            check_rlds_dataset(dataset, **CHECK)

    def test_records_that_are_not_one_episode_each(self, tmp_path):
        dataset = copy_of(tmp_path)

        def two_firsts(number, example):
            if number == 1:
                example.features.feature["steps/is_first"].int64_list.value[2] = 1

        rewrite(dataset, two_firsts)
        with pytest.raises(ValueError, match=re.escape(f"{SHARD} record 1: is_first / is_last do not mark one episode")):
            check_rlds_dataset(dataset, **CHECK)

        def short_state(number, example):
            if number == 0:
                del example.features.feature["steps/observation/qpos"].float_list.value[-1]

        dataset = copy_of(tmp_path / "again")
        rewrite(dataset, short_state)
        with pytest.raises(ValueError, match="record 0: steps/observation/qpos holds 35 numbers for 4 steps of \\[9\\]"):
            read_rlds(dataset, FEATURES, cameras=["base_camera"], task="PickCube")

        dataset = copy_of(tmp_path / "once more")
        rewrite(dataset, lambda number, example: number == 3 and example.features.feature.pop("steps/action"))
        with pytest.raises(ValueError, match="record 3 has no steps/action; it has"):
            check_rlds_dataset(dataset, **CHECK)

    def test_an_empty_instruction(self, tmp_path):
        dataset = copy_of(tmp_path)

        def silent(number, example):
            if number == 2:
                example.features.feature["steps/language_instruction"].bytes_list.value[0] = b""

        rewrite(dataset, silent)
        with pytest.raises(ValueError, match="episode 2 has steps with an empty language_instruction; set data.rlds.instruction=null"):
            read_rlds(dataset, FEATURES, cameras=["base_camera"], task="PickCube")

    @pytest.mark.slow  # ~10 s, a subprocess; check_config's callback refusing before Hydra writes: tests/scripts/test_bc.py
    def test_bc_refuses_before_writing(self, tmp_path):
        """Through scripts/bc.py: refused in the Hydra callback, before ``checkpoint_dir/hydra`` or any demo."""
        run = tmp_path / "run"
        done = subprocess.run([sys.executable, str(ROOT / "scripts" / "bc.py"), "+experiment=smoke", *OVERRIDES,
                               "data.rlds.action=actions", f"checkpoint_dir={run}", f"data.dir={tmp_path / 'data'}"],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert done.returncode != 0 and "has no step feature actions (data.rlds.action)" in done.stderr, done.stderr[-2000:]
        assert "Traceback" not in done.stderr and not run.exists() and not (tmp_path / "data").exists()
