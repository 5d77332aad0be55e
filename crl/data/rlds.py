"""RLDS / Open X-Embodiment datasets, read-only: a local TFDS dataset directory -> crl's demos.

- :func:`read_rlds`: an RLDS dataset directory -> the crl cache layout ``(frames, episodes, meta)``, as
  :func:`crl.data.lerobot.read_lerobot` returns it;
- :func:`load_rlds_dataset`: -> training rows (``bc.py data.source=rlds data.path=DIR``), through the cache's own
  :func:`~crl.data.dataset.demo_rows`: the chunk targets and pad masks are TorchRL's ``ActionChunkTransform`` over
  each episode's actions;
- :func:`check_rlds_dataset`: what a run needs of one, checked before training (``crl.pipeline.check_config``).

The format, as ``tensorflow_datasets`` writes it (checked against a dataset its ``GeneratorBasedBuilder`` wrote:
``tests/fixtures/rlds``). A dataset version is a directory of ``dataset_info.json`` (name, file format, each split's
shard file template and episodes per shard), ``features.json`` (the feature tree: ``steps``, a ``Dataset`` of step
features, beside per-episode ones) and the shards ``<name>-<split>.tfrecord-NNNNN-of-MMMMM``. Each record is one
episode: a ``tf.train.Example`` whose keys are the tree's paths joined by ``/``, each step feature holding every step's
value in order: ``steps/observation/image`` one encoded PNG or JPEG per step, a float vector ``[n]`` ``T * n`` floats,
a bool or int ``T`` int64s, text ``T`` UTF-8 strings. Each record is framed by TFRecord's length and masked CRC32C
checksums, which are checked here (the ``tfrecord`` package's reader skips them).

One RLDS step is one crl frame and one control step (frame stride 1): its observation and the action taken at it.
Every step's action is read, the last step's included, as Open X-Embodiment's converted datasets write them. Feature
names are a step's paths (``observation/image``, ``action``): :class:`RLDSFeatures`, ``data.rlds`` in
``configs/bc.yaml``. The state is the concatenation of the features ``data.rlds.state`` lists, each an entry named by
its last part (``observation/tcp_pose`` is ``tcp_pose``), which is how the policy's proprio entries are picked out.

Why not TorchRL's ``OpenXExperienceReplay``: it reads no RLDS files. Its ``root`` is where it keeps its own
memory-mapped copy (``TensorDict.load_memmap(root / dataset_id)``), which ``_download_and_preproc`` makes with
``datasets.load_dataset("jxu124/OpenX-Embodiment", dataset_id, trust_remote_code=True)``: a Hugging Face Hub
dataset script and its pickled episodes, fetched from the Hub (``datasets`` 4 no longer runs such scripts).
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from crl import keys
from crl.data.dataset import DemoDataset, demo_rows
from crl.data.lerobot_format import decode_png

__all__ = ["RLDSFeatures", "rlds_summary", "read_rlds", "load_rlds_dataset", "check_rlds_dataset", "step_features", "tfrecords"]

INFO_FILE, FEATURES_FILE = "dataset_info.json", "features.json"
#: TFDS's shard name (``dataset_info.json``'s ``filepathTemplate`` where a split does not give its own)
SHARD_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
EPISODE_MARKS = ("is_first", "is_last")  # RLDS's marks of an episode's first and last step


@dataclass(frozen=True)
class RLDSFeatures:
    """Which of an RLDS dataset's step features are crl's (``data.rlds`` in ``configs/bc.yaml``), named as a step's
    paths (``observation/image``; a leading ``steps/`` is dropped). ``state``: the features whose concatenation is the
    state, each an entry named by its last part; ``instruction``: ``None`` gives every step the task's instruction;
    ``cameras``: the image feature of each camera (``base_camera`` reads ``observation/image``, Open X-Embodiment's main
    camera; a camera not named reads ``observation/<camera>``); ``split``: the TFDS split read."""

    state: tuple[str, ...] = ("observation/state",)
    action: str = "action"
    instruction: str | None = "language_instruction"
    cameras: Mapping[str, str] = field(default_factory=lambda: {"base_camera": "observation/image"})
    split: str = "train"

    def __post_init__(self):
        state = (self.state,) if isinstance(self.state, str) else tuple(self.state)
        if not state:
            raise ValueError("data.rlds.state=[]: name the step feature(s) the state is made of, e.g. [observation/state]")
        strip = lambda name: str(name).removeprefix("steps/")  # noqa: E731
        object.__setattr__(self, "state", tuple(strip(s) for s in state))
        object.__setattr__(self, "action", strip(self.action))
        object.__setattr__(self, "instruction", None if self.instruction is None else strip(self.instruction))
        object.__setattr__(self, "cameras", {c: strip(f) for c, f in dict(self.cameras).items()})

    def camera(self, name: str) -> str:
        return self.cameras.get(name, f"observation/{name}")

    @classmethod
    def from_config(cls, config: Mapping | None) -> RLDSFeatures:
        config = dict(config or {})
        given = {k: config[k] for k in ("state", "action", "cameras", "split") if config.get(k)}
        if "instruction" in config:  # null is a setting: the task's instruction
            given["instruction"] = config["instruction"]
        return cls(**given)


def _crc32c():
    try:
        import crc32c
        from tfrecord import example_pb2
    except ImportError:
        raise ImportError("RLDS datasets are TFRecord files of tf.train.Example protos: pip install -e '.[rlds]' "
                          "(tfrecord, which brings crc32c)") from None
    return crc32c, example_pb2


def _masked_crc(data: bytes | memoryview) -> int:
    """TFRecord's checksum: CRC32C, rotated right by 15 bits, plus a constant (tensorflow/core/lib/hash/crc32c.h)."""
    crc = _crc32c()[0].crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def tfrecords(path: str | os.PathLike, what: str = "the dataset") -> Iterator[bytes]:
    """The records of the TFRecord file ``path``, each length and record checked against its CRC: a file cut short
    or with a changed byte is an error naming it (``what``: e.g. ``data.path=DIR``)."""
    path = Path(path)
    with path.open("rb") as file:
        number = 0
        while header := file.read(12):  # uint64 length, uint32 masked CRC of those 8 bytes
            if len(header) < 12:
                raise ValueError(f"{what}: {path} ends inside record {number}'s header (truncated?)")
            (length,), (crc,) = struct.unpack("<Q", header[:8]), struct.unpack("<I", header[8:])
            if _masked_crc(header[:8]) != crc:
                raise ValueError(f"{what}: {path}: record {number}'s length fails its CRC (corrupt, or not a TFRecord file)")
            record, footer = file.read(length), file.read(4)
            if len(record) < length or len(footer) < 4:
                raise ValueError(f"{what}: {path} ends inside record {number} (truncated?)")
            if _masked_crc(record) != struct.unpack("<I", footer)[0]:
                raise ValueError(f"{what}: {path}: record {number} fails its CRC (corrupt)")
            yield record
            number += 1


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{what}: {path} is not valid JSON (truncated or corrupt?): {error}") from None


def _dimensions(spec: Mapping) -> list[int]:
    return [int(d) for d in spec.get("shape", {}).get("dimensions", [])]  # -1: any size


def _flatten(node: Mapping, prefix: str, out: dict) -> None:
    """``features.json``'s tree (TFDS's ``FeaturesDict`` proto as JSON) as ``{path: {"kind", "dtype", "shape", ...}}``."""
    if "featuresDict" in node:
        for name, child in node["featuresDict"].get("features", {}).items():
            _flatten(child, f"{prefix}{name}/", out)
        return
    name = prefix.rstrip("/")
    if "sequence" in node:
        out[name] = {"kind": "sequence", "feature": node["sequence"].get("feature", {})}
    elif "image" in node:
        spec = node["image"]
        out[name] = {"kind": "image", "dtype": spec.get("dtype", "uint8"), "shape": _dimensions(spec),
                     "format": spec.get("encodingFormat") or "png"}
    elif "tensor" in node:
        spec = node["tensor"]
        out[name] = {"kind": "tensor", "dtype": spec.get("dtype"), "shape": _dimensions(spec), "encoding": spec.get("encoding", "none")}
    elif "text" in node:
        out[name] = {"kind": "text"}
    else:
        out[name] = {"kind": node.get("pythonClassName", "unknown")}


def step_features(root: Path, what: str) -> dict[str, dict]:
    """The step features of ``features.json`` by path (``observation/image``: ``{"kind": "image", "shape": [...]}``)."""
    tree = _read_json(root / FEATURES_FILE, what)
    if "featuresDict" not in tree:
        raise ValueError(f"{what}: {root / FEATURES_FILE} has no featuresDict at its top, as tensorflow_datasets writes it")
    top: dict = {}
    _flatten(tree, "", top)
    if top.get("steps", {}).get("kind") != "sequence":
        raise ValueError(f"{what}: {root / FEATURES_FILE} has no 'steps' sequence of step features; it has {sorted(top)}: "
                         "not an RLDS dataset")
    steps: dict = {}
    _flatten(top["steps"]["feature"], "", steps)
    return steps


def _find_versions(root: Path) -> list[str]:
    return sorted(str(p.parent.relative_to(root)) for depth in ("*", "*/*") for p in root.glob(f"{depth}/{INFO_FILE}"))


def rlds_summary(root: str | os.PathLike, what: str | None = None, split: str = "train") -> dict:
    """What a run's spec takes from an RLDS dataset, cheaply (its two JSON files): ``episodes`` (of ``split``),
    ``frame_stride`` (1: a frame per step), ``name``, ``version``, ``features`` (:func:`step_features`) and
    ``shards`` (``[(path, episodes)]``)."""
    root = Path(root)
    what = what or f"data.path={root}"
    if not root.is_dir():
        raise FileNotFoundError(f"{what} is not a directory; expected an RLDS (TFDS) dataset directory")
    for name in (INFO_FILE, FEATURES_FILE):
        if not (root / name).is_file():
            below = _find_versions(root)
            hint = f"; it holds the TFDS dataset versions {below}: point data.path at one" if below else ""
            raise FileNotFoundError(f"{what}: no {name} in {root}; expected a TFDS dataset version directory ({INFO_FILE}, "
                                    f"{FEATURES_FILE}, <name>-{split}.tfrecord-00000-of-NNNNN, ...){hint}")
    info = _read_json(root / INFO_FILE, what)
    if info.get("fileFormat", "tfrecord") != "tfrecord":
        raise ValueError(f"{what}: its shards are {info['fileFormat']} files; crl reads TFDS's tfrecord shards")
    splits = {s.get("name"): s for s in info.get("splits", [])}
    if split not in splits:
        raise ValueError(f"{what} has no split {split!r} (data.rlds.split); it has {sorted(splits)}")
    lengths = [int(n) for n in splits[split].get("shardLengths", [])]
    template = splits[split].get("filepathTemplate") or SHARD_TEMPLATE
    shards = [(root / template.format(DATASET=info["name"], SPLIT=split, FILEFORMAT="tfrecord",
                                      SHARD_X_OF_Y=f"{i:05d}-of-{len(lengths):05d}"), n) for i, n in enumerate(lengths)]
    found = sorted(root.glob(f"{info['name']}-{split}.tfrecord-*"))
    missing = [p.name for p, _ in shards if not p.is_file()]
    if not shards or not found or missing:
        raise FileNotFoundError(f"{what}: {'shards ' + str(missing) + ' missing' if missing and found else 'no shards found'} of "
                                f"split {split!r} ({INFO_FILE} lists {len(shards)}: "
                                f"{template.format(DATASET=info['name'], SPLIT=split, FILEFORMAT='tfrecord', SHARD_X_OF_Y='NNNNN-of-MMMMM')})")
    return {"episodes": sum(lengths), "frame_stride": 1, "name": info["name"], "version": info.get("version"),
            "features": step_features(root, what), "shards": shards}


def _episode(record: bytes, found: Mapping[str, dict], names: Sequence[str], where: str) -> dict[str, np.ndarray | list]:
    """The step features ``names`` of one episode's record: ``[T, *shape]`` arrays, a list of ``T`` bytes for images
    and text; ``where`` names the record in errors."""
    example = _crc32c()[1].Example()
    try:
        example.ParseFromString(record)
    except Exception as error:  # protobuf's DecodeError and the like
        raise ValueError(f"{where} is not a tf.train.Example: {error}") from None
    stored = example.features.feature
    out: dict = {}
    for name in [*EPISODE_MARKS, *names]:
        if f"steps/{name}" not in stored:
            raise ValueError(f"{where} has no steps/{name}; it has {sorted(stored)}")
        feature = stored[f"steps/{name}"]
        kind = feature.WhichOneof("kind")
        values = getattr(feature, kind).value if kind else []
        spec = found[name]
        if spec["kind"] in ("image", "text"):
            out[name] = list(values)
            continue
        shape = spec["shape"]
        dtype = np.float32 if kind == "float_list" else np.int64
        array = np.asarray(values, dtype=dtype)
        steps = len(out[EPISODE_MARKS[0]]) if name not in EPISODE_MARKS else len(array)
        if array.size != steps * int(np.prod(shape)):
            raise ValueError(f"{where}: steps/{name} holds {array.size} numbers for {steps} steps of {shape}")
        out[name] = array.reshape(steps, *shape)
    steps = len(out["is_first"])
    if steps == 0:
        raise ValueError(f"{where} has no steps")
    marks = out["is_first"].astype(bool), out["is_last"].astype(bool)
    if len(marks[1]) != steps or not marks[0][0] or marks[0][1:].any() or not marks[1][-1] or marks[1][:-1].any():
        raise ValueError(f"{where}: is_first / is_last do not mark one episode (first step first, last step last)")
    for name, value in out.items():
        if len(value) != steps:
            raise ValueError(f"{where}: steps/{name} has {len(value)} values for {steps} steps")
    return out


def _read_episodes(root: Path, summary: dict, names: Sequence[str], what: str, limit: int | None = None) -> Iterator[dict]:
    """Every episode of the split (at most ``limit``), each record CRC-checked; a shard holding other than the number
    of episodes ``dataset_info.json`` gives is an error."""
    read = 0
    for path, expected in summary["shards"]:
        count = 0
        for count, record in enumerate(tfrecords(path, what), start=1):
            yield _episode(record, summary["features"], names, f"{what}: {path.name} record {count - 1}")
            read += 1
            if limit is not None and read >= limit:
                return
        if count != expected:
            raise ValueError(f"{what}: {path} holds {count} episodes, {INFO_FILE} says {expected} (a shard cut short or replaced?)")


def _check_features(found: Mapping[str, dict], features: RLDSFeatures, cameras: Sequence[str], what: str,
                    image_size: int | None = None, action_dim: int | None = None) -> None:
    wanted = {"data.rlds.action": features.action, **{f"data.rlds.state[{i}]": s for i, s in enumerate(features.state)},
              **{f"camera {c}": features.camera(c) for c in cameras}}
    if features.instruction is not None:
        wanted["data.rlds.instruction"] = features.instruction
    wanted.update({f"RLDS's {m}": m for m in EPISODE_MARKS})
    missing = [f"{feature} ({role})" for role, feature in wanted.items() if feature not in found]
    if missing:
        raise ValueError(f"{what} has no step feature {', '.join(missing)}; its step features are {sorted(found)} "
                         "(map crl's names to its with data.rlds.*)")
    for c in cameras:
        spec = found[features.camera(c)]
        if spec["kind"] != "image":
            raise ValueError(f"{what}: {features.camera(c)} (camera {c}) is a {spec['kind']} feature; crl reads Image features")
        if image_size is not None and spec["shape"] not in ([image_size, image_size, 3], [-1, -1, 3]):
            raise ValueError(f"{what}: {features.camera(c)} holds {spec['shape']} images; the policy reads {image_size} px "
                             f"([{image_size}, {image_size}, 3]; model.vision.image_size)")
    for role, name in (("action", features.action), *(("state", s) for s in features.state)):
        spec = found[name]
        if spec["kind"] != "tensor" or len(spec["shape"]) != 1 or spec["shape"][0] < 1 or not str(spec["dtype"]).startswith("float"):
            raise ValueError(f"{what}: {name} ({role}) is {spec['kind']} {spec.get('dtype', '')} {spec.get('shape', '')}; "
                             "expected a float vector of a fixed size")
        if spec["encoding"] != "none":
            raise ValueError(f"{what}: {name} ({role}) is stored encoded (encoding={spec['encoding']}); crl reads plain tensors")
    size = found[features.action]["shape"][0]
    if action_dim is not None and size != action_dim:
        raise ValueError(f"{what}: {features.action} has {size} numbers per action; the task acts with {action_dim} "
                         "(env.control_mode and its arms)")
    if features.instruction is not None and found[features.instruction]["kind"] != "text":
        raise ValueError(f"{what}: {features.instruction} (data.rlds.instruction) is not a Text feature")


def _decode(data: bytes, name: str, where: str) -> np.ndarray:
    try:
        return decode_png(data)
    except Exception as error:  # PIL raises several kinds for bytes that are no image
        raise ValueError(f"{where}: a {name} frame is not an image: {error}") from None


def read_rlds(root: str | os.PathLike, features: RLDSFeatures = RLDSFeatures(), *, cameras: Sequence[str], task: str,
              num_demos: int | None = None) -> tuple[TensorDict, TensorDict, dict]:
    """The RLDS dataset ``root`` (a TFDS version directory) in the crl cache's layout: ``(frames, episodes, meta)``
    as :func:`~crl.data.dataset.demo_rows` takes them, one frame per step. ``cameras``: the cameras to read; ``task``:
    the crl task the rows are of; ``num_demos``: the first episodes only (``None``: all)."""
    root = Path(root)
    what = f"data.path={root}"
    summary = rlds_summary(root, what, features.split)
    found = summary["features"]
    _check_features(found, features, cameras, what)
    names = [features.action, *features.state, *(features.camera(c) for c in cameras)]
    names += [features.instruction] if features.instruction is not None else []
    images: dict[str, list] = {c: [] for c in cameras}
    states, actions, episode, step, said = [], [], [], [], []
    for number, steps in enumerate(_read_episodes(root, summary, list(dict.fromkeys(names)), what, num_demos)):
        length = len(steps["is_first"])
        for c in cameras:
            images[c] += [_decode(b, features.camera(c), f"{what}: episode {number}") for b in steps[features.camera(c)]]
        states.append(np.concatenate([steps[s] for s in features.state], axis=1))
        actions.append(steps[features.action])
        episode += [number] * length
        step += list(range(length))
        if features.instruction is not None:
            text = [b.decode("utf-8", errors="replace") for b in steps[features.instruction]]
            if not all(t.strip() for t in text):
                raise ValueError(f"{what}: episode {number} has steps with an empty {features.instruction}; set "
                                 "data.rlds.instruction=null to give every step the task's instruction")
            said += text
    if not actions:
        raise ValueError(f"{what} holds no episodes")
    for c in cameras:
        shapes = {image.shape for image in images[c]}
        if len(shapes) > 1:
            raise ValueError(f"{what}: {features.camera(c)} holds images of several sizes {sorted(shapes)}")
    if features.instruction is None:
        from crl.envs.tasks import get_task

        said = [get_task(task).instruction] * len(episode)
    instructions = list(dict.fromkeys(said))
    lengths = [len(a) for a in actions]
    padded = np.zeros((len(actions), max(lengths), actions[0].shape[-1]), dtype=np.float32)
    for i, a in enumerate(actions):
        padded[i, : len(a)] = a
    image = {c: torch.from_numpy(np.stack(images[c])).permute(0, 3, 1, 2).contiguous() for c in cameras}  # [M, 3, H, W]
    index = {text: i for i, text in enumerate(instructions)}
    frames = TensorDict({keys.OBSERVATION_KEY: {"image": image, "state": torch.from_numpy(np.concatenate(states).astype(np.float32))},
                         "episode": torch.tensor(episode), "step": torch.tensor(step),
                         keys.INSTRUCTION_ID_KEY: torch.tensor([index[t] for t in said], dtype=torch.int64)}, batch_size=[len(episode)])
    episodes = TensorDict({keys.ACTION_KEY: torch.from_numpy(padded), "length": torch.tensor(lengths)}, batch_size=[len(actions)])
    layout = [{"path": s, "size": int(found[s]["shape"][0])} for s in features.state]
    meta = {"spec": {"task": task, "frame_stride": 1}, "instruction": instructions[0], "instructions": instructions, "seeds": [],
            "num_demos": len(actions), "num_frames": len(episode), "num_steps": int(sum(lengths)), "state_layout": layout,
            "rlds": {"path": str(root.resolve()), "name": summary["name"], "version": summary["version"], "split": features.split,
                     "features": {"state": list(features.state), "action": features.action, "instruction": features.instruction,
                                  "cameras": {c: features.camera(c) for c in cameras}}}}
    return frames, episodes, meta


def load_rlds_dataset(root: str | os.PathLike, chunk_size: int, features: RLDSFeatures = RLDSFeatures(), *, cameras: Sequence[str],
                      task: str, proprio: Sequence[str] | None = None, num_demos: int | None = None) -> DemoDataset:
    """Training rows from the RLDS dataset ``root``, made as :func:`~crl.data.dataset.load_demo_dataset` makes a
    cache's (:func:`read_rlds`, then :func:`~crl.data.dataset.demo_rows`); each row carries its step's instruction.

    Example:
        >>> features = RLDSFeatures(state=["observation/qpos", "observation/tcp_pose"])
        >>> rows = load_rlds_dataset("tests/fixtures/rlds/pickcube_smoke/1.0.0", chunk_size=4, features=features,
        ...                          cameras=["base_camera"], task="PickCube", proprio=["qpos", "tcp_pose"])
        >>> rows.data.shape
        torch.Size([14])
    """
    frames, episodes, meta = read_rlds(root, features, cameras=cameras, task=task, num_demos=num_demos)
    _select(meta["state_layout"], proprio, features, f"data.path={root}")
    return demo_rows(frames, episodes, meta, chunk_size, proprio=proprio, num_demos=num_demos, source=f"data.path={root}")


def _select(layout: Sequence[Mapping], proprio: Sequence[str] | None, features: RLDSFeatures, what: str) -> None:
    from crl.envs.maniskill import select_state_entries

    try:
        select_state_entries([tuple(e["path"].split("/")) for e in layout], proprio)
    except ValueError:
        entries = [e["path"].rpartition("/")[2] for e in layout]
        raise ValueError(f"{what}: data.rlds.state={list(features.state)} holds the state entries {entries}; the policy "
                         f"reads {list(proprio)} (env.proprio, the task's by default): list one step feature per entry in "
                         "data.rlds.state, each named by its last part (observation/qpos is qpos)") from None


def check_rlds_dataset(root: str | os.PathLike, *, features: RLDSFeatures, cameras: Sequence[str], image_size: int,
                       action_dim: int | None, proprio: Sequence[str] | None, num_demos: int | None = None) -> dict:
    """Everything a run reads of the RLDS dataset ``root``, checked before training, each refusal naming what is
    missing or wrong: the TFDS directory (``dataset_info.json``, ``features.json``, every shard of the split), a step
    feature for each state entry, the action, the instruction and every camera of ``cameras`` (Image features of
    ``image_size`` px), actions of ``action_dim`` numbers, state entries holding ``proprio``, ``num_demos``
    episodes, and every record of every shard (its CRCs, the episode it holds, the count ``dataset_info.json`` gives;
    the first episode's frames decoded). Returns :func:`rlds_summary`'s."""
    root = Path(root)
    what = f"data.path={root}"
    summary = rlds_summary(root, what, features.split)
    found = summary["features"]
    _check_features(found, features, cameras, what, image_size, action_dim)
    if proprio is not None:
        _select([{"path": s} for s in features.state], proprio, features, what)
    if num_demos is not None and num_demos > summary["episodes"]:
        raise ValueError(f"data.num_demos={num_demos}, but {what} holds {summary['episodes']} episodes (split {features.split!r})")
    names = list(dict.fromkeys([features.action, *features.state, *(features.camera(c) for c in cameras),
                                *([features.instruction] if features.instruction is not None else [])]))
    for number, steps in enumerate(_read_episodes(root, summary, names, what)):
        for c in cameras if number == 0 else ():
            frame = _decode(steps[features.camera(c)][0], features.camera(c), f"{what}: episode 0")
            if frame.shape != (image_size, image_size, 3):
                raise ValueError(f"{what}: {features.camera(c)}'s first frame is {list(frame.shape)}; the policy reads "
                                 f"[{image_size}, {image_size}, 3] (model.vision.image_size)")
    return summary

