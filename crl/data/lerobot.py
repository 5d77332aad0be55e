"""crl's demos as LeRobot datasets and back (the v3.0 format: :mod:`crl.data.lerobot_format`).

- :func:`export_lerobot`: a crl demo cache -> a LeRobot dataset directory (``scripts/export_dataset.py``);
- :func:`load_lerobot_dataset`: a LeRobot dataset directory -> training rows (``bc.py data.source=lerobot
  data.path=DIR``), through the cache's own :func:`~crl.data.dataset.demo_rows`: the chunk targets and pad masks are
  TorchRL's ``ActionChunkTransform`` over each episode's actions, as for a cache;
- :func:`check_lerobot_dataset`: what a run needs of one, checked before training (``crl.pipeline.check_config``).

Frames and actions. A crl cache keeps the frame and state of every ``frame_stride``-th step and the action of every
step. The export writes one row per kept frame: ``fps`` is ManiSkill's control frequency over the stride, ``action``
the action executed at the frame's step, and where the stride is above 1, ``crl.step_actions`` holds the actions of
all ``stride`` steps from that frame to the next (``[stride * A]``, step-major, zero after ``crl.num_steps`` of them
at an episode's end). Reading it back rebuilds every step's action exactly, so the chunk targets equal the cache's. A
dataset without those columns (any other LeRobot dataset, or an export at stride 1) is one row per control step:
its ``action`` column is every step's action. The state keeps every entry the cache holds, each column named
``<entry>/<i>`` (``agent/qpos/0``), which is how an import selects the task's proprio entries from it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from crl import keys
from crl.data.dataset import EPISODES_DIR, FRAMES_DIR, META_FILE, DemoDataset, demo_rows
from crl.data.lerobot_format import (DATA_PATH, Episode, column_array, data_files, decode_png, read_info, read_table, read_tasks,
                                     write_dataset)
from crl.io import staged_directory

__all__ = ["LeRobotFeatures", "CRL_META", "STEP_ACTIONS", "NUM_STEPS", "CONTROL_FREQ", "action_size", "export_lerobot",
           "read_lerobot", "load_lerobot_dataset", "lerobot_summary", "check_lerobot_dataset"]

CRL_META = "meta/crl.json"  # crl's own record beside LeRobot's: the cache's spec, seeds, stride (LeRobot readers ignore it)
STEP_ACTIONS, NUM_STEPS = "crl.step_actions", "crl.num_steps"  # no "action" / "observation" prefix: LeRobot policies skip them
#: ManiSkill's control frequency (``SimConfig.control_freq``), which none of crl's tasks changes: a cache's steps are 50 ms
CONTROL_FREQ = 20
#: action numbers per Panda arm in each control mode (ManiSkill's controllers: position 3 / pose 6 / joints 7, + gripper)
ACTION_SIZES = {"pd_ee_delta_pos": 4, "pd_ee_delta_pose": 7, "pd_joint_delta_pos": 8, "pd_joint_pos": 8}
#: what each number of one arm's action is, per control mode (the names LeRobot datasets give their action features)
ACTION_NAMES = {"pd_ee_delta_pos": ["x", "y", "z", "gripper"], "pd_ee_delta_pose": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"],
                **{mode: [f"joint_{i}" for i in range(7)] + ["gripper"] for mode in ("pd_joint_delta_pos", "pd_joint_pos")}}


@dataclass(frozen=True)
class LeRobotFeatures:
    """Which of a LeRobot dataset's features are crl's (``data.lerobot`` in ``configs/bc.yaml``): ``state`` and
    ``action`` name the state and action features, ``cameras`` the image feature of each camera (a camera not named
    reads ``observation.images.<camera>``, LeRobot's convention)."""

    state: str = "observation.state"
    action: str = "action"
    cameras: Mapping[str, str] = field(default_factory=dict)

    def camera(self, name: str) -> str:
        return self.cameras.get(name, f"observation.images.{name}")

    @classmethod
    def from_config(cls, config: Mapping | None) -> LeRobotFeatures:
        config = dict(config or {})
        return cls(state=config.get("state") or cls.state, action=config.get("action") or cls.action,
                   cameras=dict(config.get("cameras") or {}))


def action_size(control_mode: str, num_agents: int = 1) -> int | None:
    """Numbers per action of ``num_agents`` Panda arms in ``control_mode``; ``None`` where crl does not know it."""
    size = ACTION_SIZES.get(control_mode)
    return None if size is None else size * num_agents


def action_names(control_mode: str, num_agents: int, size: int) -> list[str] | None:
    """The names of an action's ``size`` numbers (``arm<i>.`` before each arm's where there are several); ``None``
    where the control mode is not one crl knows or the size is not its."""
    names = ACTION_NAMES.get(control_mode)
    if names is None or len(names) * num_agents != size:
        return None
    return names if num_agents == 1 else [f"arm{i}.{n}" for i in range(num_agents) for n in names]


def _state_names(layout: Sequence[Mapping]) -> list[str]:
    return [f"{entry['path']}/{i}" for entry in layout for i in range(entry["size"])]


def _layout_from_names(names) -> list[dict] | None:
    """The state layout (``[{"path", "size"}]``) that column names ``<entry>/<i>`` spell, or ``None``."""
    if not isinstance(names, list) or not names:
        return None
    layout: list[dict] = []
    for name in names:
        path, _, index = str(name).rpartition("/")
        if not path or not index.isdigit():
            return None
        if layout and layout[-1]["path"] == path and int(index) == layout[-1]["size"]:
            layout[-1]["size"] += 1
        elif int(index) == 0 and all(entry["path"] != path for entry in layout):
            layout.append({"path": path, "size": 1})
        else:
            return None
    return layout


def _frame_rate(fps: float | None, stride: int) -> float | int:
    if fps is None:
        fps = CONTROL_FREQ / stride
    if not fps > 0:
        raise ValueError(f"fps={fps} must be positive")
    return int(fps) if float(fps).is_integer() else float(fps)


def export_lerobot(cache: str | os.PathLike, out: str | os.PathLike, fps: float | None = None,
                   robot_type: str | None = None) -> Path:
    """The crl demo cache ``cache`` as the LeRobot v3.0 dataset ``out`` (a new directory; written beside it, then
    renamed into place). ``fps``: ``None`` gives the frames' real rate (20 Hz / ``frame_stride``: 5 at stride 4, 2.5 at
    8); another value relabels the timestamps (``frame_index / fps``). ``robot_type``: ``None`` gives the cache's robot.

    Example:
        >>> export_lerobot("data/PickCube-400demos-64px-s4-<hash>", "exports/pickcube")  # doctest: +SKIP
    """
    cache, out = Path(cache), Path(out)
    if not (cache / META_FILE).is_file():
        raise FileNotFoundError(f"cache={cache} is not a crl demo cache (no {META_FILE}); expected a directory under data/")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"out={out} exists and is not an empty directory; choose a new one")
    meta = json.loads((cache / META_FILE).read_text())
    frames, episodes = TensorDict.load_memmap(cache / FRAMES_DIR), TensorDict.load_memmap(cache / EPISODES_DIR)
    spec, stride = meta["spec"], int(meta["spec"]["frame_stride"])
    cameras = list(spec["cameras"])
    images = {c: frames[keys.IMAGE_KEY, c] for c in cameras}
    state = frames[keys.STATE_KEY].numpy()
    actions, lengths = episodes[keys.ACTION_KEY].numpy(), episodes["length"].tolist()
    action_dim = actions.shape[-1]
    features = {f"observation.images.{c}": {"dtype": "image", "shape": [*images[c].shape[2:], 3],
                                             "names": ["height", "width", "channels"]} for c in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": [state.shape[-1]],
                                     "names": _state_names(meta["state_layout"]) if "state_layout" in meta else None}
    robots = spec.get("robot_uids")
    num_agents = len(robots) if isinstance(robots, list) else 1
    features["action"] = {"dtype": "float32", "shape": [action_dim], "names": action_names(spec["control_mode"], num_agents, action_dim)}
    if stride > 1:
        features[STEP_ACTIONS] = {"dtype": "float32", "shape": [stride * action_dim], "names": None}
        features[NUM_STEPS] = {"dtype": "int64", "shape": [1], "names": None}

    def rows():
        for e, length in enumerate(lengths):
            at = torch.nonzero(frames["episode"] == e).reshape(-1)
            steps = frames["step"][at].numpy()
            if steps.tolist() != list(range(0, length, stride)):
                raise ValueError(f"cache={cache}: episode {e}'s frames are at steps {steps.tolist()}, not every {stride}-th "
                                 f"of its {length}: not a layout the export writes")
            padded = np.zeros((length + stride, action_dim), dtype=np.float32)
            padded[:length] = actions[e, :length]
            columns = {f"observation.images.{c}": images[c][at].permute(0, 2, 3, 1).numpy() for c in cameras}
            columns.update({"observation.state": state[at.numpy()], "action": actions[e, steps]})
            if stride > 1:
                columns[STEP_ACTIONS] = np.stack([padded[s : s + stride].reshape(-1) for s in steps])
                columns[NUM_STEPS] = np.minimum(stride, length - steps)
            yield Episode(columns=columns, task_index=np.zeros(len(at), dtype=np.int64))

    robot = spec.get("robot_uids")
    robot_type = robot_type or ("+".join(robot) if isinstance(robot, list) else robot)
    with staged_directory(out) as staging:
        write_dataset(staging, features, rows(), fps=_frame_rate(fps, stride), tasks=[meta["instruction"]], robot_type=robot_type)
        record = {"exported_from": str(cache.resolve()), "frame_stride": stride, "control_freq": CONTROL_FREQ,
                  "spec": spec, "instruction": meta["instruction"], "seeds": meta["seeds"], "num_steps": meta["num_steps"],
                  **({"state_layout": meta["state_layout"]} if "state_layout" in meta else {})}
        (staging / CRL_META).write_text(json.dumps(record, indent=2))
    return out


def _crl_record(root: Path) -> dict:
    path = root / CRL_META
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not valid JSON (truncated or corrupt?): {error}") from None


def lerobot_summary(root: str | os.PathLike, what: str | None = None) -> dict:
    """What a run's spec takes from a LeRobot dataset, cheaply (``meta/info.json`` and crl's record): ``episodes``,
    ``frame_stride`` (crl's export's; 1 for another dataset), ``info`` and ``crl`` (the record, ``{}`` without one)."""
    root = Path(root)
    what = what or f"data.path={root}"
    if not root.is_dir():
        raise FileNotFoundError(f"{what} is not a directory; expected a LeRobot dataset directory")
    info, record = read_info(root, what), _crl_record(root)
    stride = 1
    if STEP_ACTIONS in info["features"]:
        stride = int(record.get("frame_stride") or 0)
        if stride < 2:
            raise ValueError(f"{what}: it has {STEP_ACTIONS} (the actions between frames of crl's export) but no frame stride "
                             f"in {CRL_META}")
    return {"episodes": int(info.get("total_episodes", 0)), "frame_stride": stride, "info": info, "crl": record}


def read_lerobot(root: str | os.PathLike, features: LeRobotFeatures = LeRobotFeatures(), cameras: Sequence[str] | None = None,
                 task: str | None = None) -> tuple[TensorDict, TensorDict, dict]:
    """The LeRobot dataset ``root`` in the crl cache's layout: ``(frames, episodes, meta)`` as
    :func:`~crl.data.dataset.demo_rows` takes them. ``cameras``: the cameras to read (``None``: crl's record's, else
    every ``observation.images.*`` feature); ``task``: the crl task the rows are of (``None``: the record's)."""
    root = Path(root)
    what = f"data.path={root}"
    summary = lerobot_summary(root, what)
    info, record = summary["info"], summary["crl"]
    found = info["features"]
    if cameras is None:
        cameras = record.get("spec", {}).get("cameras") or [k.removeprefix("observation.images.") for k, f in found.items()
                                                           if f["dtype"] == "image" and k.startswith("observation.images.")]
    steps_kept = STEP_ACTIONS in found
    names = [features.camera(c) for c in cameras] + [features.state, features.action]
    names += [STEP_ACTIONS, NUM_STEPS] if steps_kept else []
    missing = [n for n in names if n not in found]
    if missing:
        raise ValueError(f"{what} has no feature(s) {missing}; it has {sorted(found)} (map crl's names to its with data.lerobot.*)")
    columns = names + ["frame_index", "episode_index", "index", "task_index"]
    import pyarrow as pa

    table = pa.concat_tables([read_table(f, columns, what) for f in data_files(root, what)])
    order = np.argsort(table.column("index").to_numpy(), kind="stable")
    table = table.take(pa.array(order))
    episode_index = table.column("episode_index").to_numpy()
    frame_index = table.column("frame_index").to_numpy()
    state = column_array(table, features.state, found[features.state]).astype(np.float32)
    action = column_array(table, features.action, found[features.action]).astype(np.float32)
    images = {}
    for c in cameras:
        column = table.column(features.camera(c)).combine_chunks()
        if found[features.camera(c)]["dtype"] != "image":
            raise ValueError(f"{what}: {features.camera(c)} is stored as {found[features.camera(c)]['dtype']}; crl reads image features")
        data = column.field("bytes").to_pylist()
        if any(b is None for b in data):
            raise ValueError(f"{what}: {features.camera(c)} has frames without their image bytes (paths only); crl reads "
                             "images embedded in the parquet, as LeRobot writes them")
        images[c] = torch.from_numpy(np.stack([decode_png(b) for b in data])).permute(0, 3, 1, 2)
    episode_ids = list(dict.fromkeys(episode_index.tolist()))
    stride = summary["frame_stride"]
    episode_actions, lengths, steps = [], [], np.zeros(len(frame_index), dtype=np.int64)
    if steps_kept:
        step_actions = column_array(table, STEP_ACTIONS, found[STEP_ACTIONS]).reshape(len(frame_index), stride, -1)
        counts = column_array(table, NUM_STEPS, found[NUM_STEPS])
    for number, episode in enumerate(episode_ids):
        rows = np.nonzero(episode_index == episode)[0]
        if frame_index[rows].tolist() != list(range(len(rows))):
            raise ValueError(f"{what}: episode {episode}'s frame_index is not 0..{len(rows) - 1} in order")
        if steps_kept:
            if not np.array_equal(step_actions[rows, 0], action[rows]) or (counts[rows[:-1]] != stride).any():
                raise ValueError(f"{what}: episode {episode}'s {STEP_ACTIONS} do not start at its actions, or cover fewer "
                                 f"than {stride} steps before its last frame: not crl's export")
            episode_actions.append(np.concatenate([step_actions[r, : counts[r]] for r in rows]))
            steps[rows] = frame_index[rows] * stride
        else:
            episode_actions.append(action[rows])
            steps[rows] = frame_index[rows]
        lengths.append(len(episode_actions[-1]))
    padded = np.zeros((len(episode_ids), max(lengths), action.shape[-1]), dtype=np.float32)
    for i, a in enumerate(episode_actions):
        padded[i, : len(a)] = a
    remap = {e: i for i, e in enumerate(episode_ids)}
    frames = TensorDict({keys.OBSERVATION_KEY: {"image": images, "state": torch.from_numpy(state)},
                         "episode": torch.tensor([remap[e] for e in episode_index.tolist()]), "step": torch.from_numpy(steps),
                         keys.INSTRUCTION_ID_KEY: torch.from_numpy(table.column("task_index").to_numpy().astype(np.int64))},
                        batch_size=[len(frame_index)])
    episodes = TensorDict({keys.ACTION_KEY: torch.from_numpy(padded), "length": torch.tensor(lengths)}, batch_size=[len(episode_ids)])
    instructions = read_tasks(root, what)
    layout = _layout_from_names(found[features.state].get("names"))
    spec = {**record.get("spec", {}), "frame_stride": stride}
    spec["task"] = task or spec.get("task")
    meta = {"spec": spec, "instruction": instructions[0], "instructions": instructions, "seeds": record.get("seeds", [])[: len(episode_ids)],
            "num_demos": len(episode_ids), "num_frames": len(frame_index), "num_steps": int(sum(lengths)),
            "lerobot": {"path": str(root.resolve()), "codebase_version": info["codebase_version"], "fps": info["fps"],
                        "features": {"state": features.state, "action": features.action,
                                     "cameras": {c: features.camera(c) for c in cameras}}},
            **({"state_layout": layout} if layout is not None else {})}
    return frames, episodes, meta


def load_lerobot_dataset(root: str | os.PathLike, chunk_size: int, features: LeRobotFeatures = LeRobotFeatures(),
                         cameras: Sequence[str] | None = None, proprio: Sequence[str] | None = None, num_demos: int | None = None,
                         task: str | None = None) -> DemoDataset:
    """Training rows from the LeRobot dataset ``root``, made as :func:`~crl.data.dataset.load_demo_dataset` makes a
    cache's (:func:`read_lerobot`, then :func:`~crl.data.dataset.demo_rows`); each row carries its task's instruction.

    Example:
        >>> rows = load_lerobot_dataset("exports/pickcube", chunk_size=8, proprio=["qpos", "tcp_pose"])  # doctest: +SKIP
    """
    frames, episodes, meta = read_lerobot(root, features, cameras, task)
    if proprio is not None and "state_layout" not in meta:
        raise ValueError(f"data.path={root}: the names of {features.state} do not say which state entry each column is "
                         f"(<entry>/<i>, as crl's export writes them), so the policy's {list(proprio)} cannot be selected")
    return demo_rows(frames, episodes, meta, chunk_size, proprio=proprio, num_demos=num_demos, source=f"data.path={root}")


def check_lerobot_dataset(root: str | os.PathLike, *, features: LeRobotFeatures, cameras: Sequence[str], image_size: int,
                          action_dim: int | None, proprio: Sequence[str] | None, num_demos: int | None = None,
                          recorded_as: Mapping | None = None) -> dict:
    """Everything a run reads of the LeRobot dataset ``root``, checked before training, each refusal naming what is
    missing or wrong: the format version, a feature for the state, the action and every camera of ``cameras`` (images
    of ``image_size`` px), actions of ``action_dim`` numbers, state columns naming ``proprio``'s entries, every parquet
    file readable with the columns read and the frame count ``info.json`` gives, ``num_demos`` episodes, and where crl
    exported it, the settings it recorded equal to ``recorded_as`` (``{field: value}`` of the run's demo spec).
    Returns :func:`lerobot_summary`'s."""
    from crl.envs.maniskill import select_state_entries

    root = Path(root)
    what = f"data.path={root}"
    summary = lerobot_summary(root, what)
    found = summary["info"]["features"]
    wanted = {"data.lerobot.state": features.state, "data.lerobot.action": features.action,
              **{f"camera {c}": features.camera(c) for c in cameras}}
    missing = [f"{feature} ({role})" for role, feature in wanted.items() if feature not in found]
    if missing:
        raise ValueError(f"{what} has no feature {', '.join(missing)}; its features are {sorted(found)}")
    for c in cameras:
        feature = found[features.camera(c)]
        if feature["dtype"] != "image":
            raise ValueError(f"{what}: {features.camera(c)} (camera {c}) is stored as {feature['dtype']!r}; crl reads image features "
                             "(PNG frames in the parquet), not videos")
        if list(feature["shape"]) != [image_size, image_size, 3]:
            raise ValueError(f"{what}: {features.camera(c)} holds {feature['shape']} images; the policy reads {image_size} px "
                             f"([{image_size}, {image_size}, 3]; model.vision.image_size)")
    for role, name in (("action", features.action), ("state", features.state)):
        if len(found[name]["shape"]) != 1 or not str(found[name]["dtype"]).startswith("float"):
            raise ValueError(f"{what}: {name} ({role}) is {found[name]['dtype']} {found[name]['shape']}; expected a float vector")
    size = found[features.action]["shape"][0]
    if action_dim is not None and size != action_dim:
        raise ValueError(f"{what}: {features.action} has {size} numbers per action; the task acts with {action_dim} "
                         "(env.control_mode and its arms)")
    if proprio is not None:
        layout = _layout_from_names(found[features.state].get("names"))
        if layout is None:
            raise ValueError(f"{what}: the names of {features.state} do not say which state entry each column is; crl needs "
                             f"them as <entry>/<i> (agent/qpos/0, ..., as its export writes) to read the policy's {list(proprio)}")
        try:
            select_state_entries([tuple(e["path"].split("/")) for e in layout], proprio)
        except ValueError as error:
            raise ValueError(f"{what}: {features.state} lacks the policy's state entries: {error}") from None
    episodes = summary["episodes"]
    if num_demos is not None and num_demos > episodes:
        raise ValueError(f"data.num_demos={num_demos}, but {what} holds {episodes} episodes")
    columns = list(dict.fromkeys(wanted.values())) + [STEP_ACTIONS, NUM_STEPS] * (STEP_ACTIONS in found) + ["episode_index", "index"]
    rows = 0
    for number, path in enumerate(data_files(root, what)):
        table = read_table(path, columns, what)
        rows += table.num_rows
        for c in cameras if number == 0 and table.num_rows else ():  # the first frame of each camera decodes
            try:
                decode_png(table.column(features.camera(c))[0]["bytes"].as_py())
            except Exception as error:  # PIL raises several kinds for bytes that are no image
                raise ValueError(f"{what}: {path}'s first {features.camera(c)} frame is not an image: {error}") from None
    if rows != summary["info"].get("total_frames"):
        raise ValueError(f"{what}: the data files hold {rows} frames, meta/info.json says {summary['info'].get('total_frames')} "
                         f"(a data file missing or cut short? expected files like {DATA_PATH.format(chunk_index=0, file_index=0)})")
    read_tasks(root, what)
    recorded = summary["crl"].get("spec", {})
    for name, value in (recorded_as or {}).items():
        theirs, ours = recorded.get(name), json.loads(json.dumps(value))
        if name == "camera_views" and theirs is not None:  # the cameras read only: a dataset may hold more
            theirs, ours = {c: theirs.get(c) for c in cameras}, {c: (ours or {}).get(c) for c in cameras}
        if name in recorded and theirs != ours:
            raise ValueError(f"{what} was exported from demos with {name}={theirs}; this run has {name}={ours} "
                             "(train with the settings the demos were made with)")
    return summary
