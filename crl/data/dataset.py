"""Demonstrations as a TensorDict dataset in TorchRL's VLA layout, built once and cached.

``build_demo_dataset`` runs: motion planning -> conversion to the control mode (both ManiSkill
tools, :mod:`crl.data.demos`), or the scripted expert acting in the control mode
(``source="expert"``, :mod:`crl.experts`) -> rendering of every ``frame_stride``-th step from the recorded
simulator states (in spawned worker processes, one simulator each) -> a memory-mapped TensorDict.
The cache directory is named by everything that changes the data (task, number of demos, control
mode, cameras and their views, resolution, stride, robot, source file); it is assembled under a temporary name and
renamed into place only when complete, so an interrupted run leaves nothing a later run mistakes
for a finished cache.

``load_demo_dataset`` turns the cache into training rows with TorchRL's ``ActionChunkTransform``
(chunk targets and ``action_is_pad`` at episode ends) and the dataset's statistics.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDict
from tqdm import tqdm

from crl import keys
from crl.data.demos import DEMO_SOURCES, convert_demos, demo_seeds, expert_demos, plan_demos
from crl.envs.tasks import get_task
from crl.io import spawn_pool

__all__ = ["combine_datasets", "DemoDatasetSpec", "DemoDataset", "instruction_ids", "build_demo_dataset", "find_larger_cache", "load_demo_dataset",
           "demo_rows", "READ_SOURCES"]

META_FILE, FRAMES_DIR, EPISODES_DIR, TRAJECTORIES = "meta.json", "frames", "episodes", "trajectories.h5"
#: ``data.source`` values whose demos are read from a dataset directory (``data.path``), not made: a LeRobot dataset
#: (:mod:`crl.data.lerobot`), an RLDS / Open X-Embodiment one (:mod:`crl.data.rlds`); a spec of one describes the rows
#: read (task, cameras, image size, stride) and names no cache
READ_SOURCES = ("lerobot", "rlds")  # the keys of crl.data.sources.DATASET_SOURCES (tested equal)


@dataclass(frozen=True)
class DemoDatasetSpec:
    """Everything that changes the cached data (and so names the cache)."""

    task: str
    num_demos: int
    image_size: int
    frame_stride: int = 1
    control_mode: str | None = None  # None: the task's
    cameras: tuple[str, ...] | None = None  # None: the task's
    robot_uids: str | tuple[str, ...] | None = None  # None: the task's
    camera_views: dict | None = None  # None: the task's (crl.envs.tasks.TaskSpec.camera_views)
    demo_path: str | None = None  # your own ManiSkill .h5 trajectories (with env states)
    source: str | None = None  # without demo_path: "planner" (ManiSkill's) or "expert" (crl's); None: the task's
    expert_noise: float = 0.0  # source=expert: std of the noise the env executes on top of the expert's action (DART)
    expert_detour: int = 0  # source=expert, colour suite: up to this many first steps toward a cube the task does not name

    def __post_init__(self):
        task = get_task(self.task)  # an unknown task fails here, listing the known ones
        object.__setattr__(self, "control_mode", self.control_mode or task.control_mode)
        object.__setattr__(self, "cameras", tuple(self.cameras or task.cameras))
        robot = self.robot_uids or task.robot_uids
        object.__setattr__(self, "robot_uids", tuple(robot) if isinstance(robot, list) else robot)
        # the task's views (an added camera's merged with what is given of it), so equal renderings share a cache key
        given = {} if self.camera_views is None else {"camera_views": self.camera_views}
        object.__setattr__(self, "camera_views", task.with_overrides(cameras=self.cameras, **given).camera_views)
        if self.num_demos < 1:
            raise ValueError(f"data.num_demos={self.num_demos} must be >= 1")
        if self.frame_stride < 1:
            raise ValueError(f"data.frame_stride={self.frame_stride} must be >= 1")
        if self.source is None:
            object.__setattr__(self, "source", self._default_source(task))
        if self.source not in (*DEMO_SOURCES, *READ_SOURCES):
            raise ValueError(f"data.source={self.source!r} is not a demo source; expected one of {[*DEMO_SOURCES, *READ_SOURCES]}")
        if self.source in READ_SOURCES and self.demo_path is not None:
            raise ValueError(f"data.demo_path={self.demo_path} is a ManiSkill trajectory file, which data.source={self.source} "
                             "does not read: leave data.demo_path unset and name the dataset directory with data.path")
        if self.expert_noise and (self.source != "expert" or not self.expert_noise > 0):
            raise ValueError(f"data.expert_noise={self.expert_noise}: a standard deviation >= 0 for data.source=expert "
                             f"(the scripted expert's demos; here data.source={self.source})")
        if self.expert_detour:
            from crl.envs.tasks import color_tasks

            if not (isinstance(self.expert_detour, int) and self.expert_detour > 0) or self.source != "expert" or self.task not in color_tasks():
                raise ValueError(f"data.expert_detour={self.expert_detour}: a number of steps >= 0 for data.source=expert on a scene with "
                                 f"cubes the task does not name (the colour suite's {sorted(color_tasks())}); here {self.task} "
                                 f"with data.source={self.source}")
        if self.source == "expert":
            if self.demo_path is not None:
                raise ValueError("data.source=expert generates its demos: leave data.demo_path unset (or use data.source=planner)")
            from crl.experts import check_expert

            check_expert(task.env_id, self.control_mode)
        if self.demo_path is not None:
            _check_trajectory_file(Path(self.demo_path))

    def _default_source(self, task) -> str:
        """The task's demo source, or the planner where the expert cannot make these demos: your own
        file is planner-style data (converted, never re-generated), and each expert acts in one
        control mode only."""
        from crl.experts import EXPERTS

        expert = EXPERTS.get(task.env_id)
        if self.demo_path or task.demo_source == "planner" or (expert is not None and self.control_mode == expert.control_mode):
            return "planner" if self.demo_path else task.demo_source
        return "planner"

    @property
    def key(self) -> str:
        fields = asdict(self)
        if fields["source"] == "planner":  # the key of caches made before sources existed
            del fields["source"]
        if not fields["expert_noise"]:  # and before noise existed
            del fields["expert_noise"]
        if not fields["expert_detour"]:  # and before detours existed
            del fields["expert_detour"]
        env_id = get_task(self.task).env_id
        if not env_id.endswith("-v1"):  # a re-versioned task (its scene changed) never reads the old version's caches
            fields["env_id"] = env_id
        if self.demo_path:  # a different file at the same path is different data
            stat = Path(self.demo_path).stat()
            fields["demo_file"] = [str(Path(self.demo_path).resolve()), stat.st_size, stat.st_mtime_ns]
        digest = hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:10]
        return f"{self.task}-{self.num_demos}demos-{self.image_size}px-s{self.frame_stride}-{digest}"


def instruction_ids(texts: Sequence[str], instructions: Sequence[str]) -> torch.Tensor:
    """The index of each of ``texts`` in ``instructions`` (a dataset's list), int64; an instruction
    not in the list is an error naming it."""
    index = {text: i for i, text in enumerate(instructions)}
    unknown = sorted({t for t in texts if t not in index})
    if unknown:
        raise ValueError(f"instruction(s) {unknown} are not among the dataset's {list(instructions)}")
    return torch.tensor([index[t] for t in texts], dtype=torch.int64)


@dataclass
class DemoDataset:
    """Training rows ``[M]`` in the VLA layout, with the statistics the policy normalises by."""

    data: TensorDict  # observation.image.<cam> u8 [M,3,H,W], observation.state [M,P], vla_action.chunk [M,H,A],
    #                   action_is_pad [M,H], instruction_id int64 [M]
    instruction: str  # the task's (the first of ``instructions``)
    stats: dict[str, torch.Tensor]
    seeds: list[int]  # episode seeds of the demos: evaluate on others
    meta: dict = field(default_factory=dict)
    #: every instruction a row may carry; row i's is ``instructions[data["instruction_id"][i]]``
    instructions: list[str] = field(default_factory=list)

    def __post_init__(self):
        if not self.instructions:
            self.instructions = [self.instruction]
        if keys.INSTRUCTION_ID_KEY not in self.data.keys():  # one instruction for every row
            self.data[keys.INSTRUCTION_ID_KEY] = torch.zeros(self.data.shape[0], dtype=torch.int64)

    def instruction_ids(self, texts: Sequence[str]) -> torch.Tensor:
        """The ids of ``texts`` in :attr:`instructions` (an unknown instruction is an error naming it)."""
        return instruction_ids(texts, self.instructions)

    def instruction_texts(self, ids: torch.Tensor) -> list[str]:
        """Row instructions as text, for the policy: ``ids`` -> ``[instructions[i], ...]``."""
        return [self.instructions[i] for i in ids.reshape(-1).tolist()]


def combine_datasets(parts: Sequence[tuple[DemoDataset, Sequence[str]]]) -> DemoDataset:
    """One training set from several tasks' datasets, each row tagged with its own instruction.

    ``parts``: ``(dataset, phrasings)`` per task; the rows of a dataset's episode ``e`` carry
    ``phrasings[e % len(phrasings)]`` (the phrasings take the episodes in turn). The statistics
    are those of all rows and all demo actions together, combined exactly from each part's
    (count, mean, std). Every part must have the same state and action layout.

    Example:
        >>> suite = combine_datasets([(pick, ["pick up the red cube", "lift the red cube"]), (stack, ["stack ..."])])
    """
    if not parts:
        raise ValueError("combine_datasets needs at least one (dataset, phrasings) part")
    first = parts[0][0]
    for dataset, phrasings in parts:
        if not phrasings or isinstance(phrasings, str):
            raise ValueError(f"phrasings={phrasings!r} must be a non-empty list of instructions")
        for key in (keys.STATE_KEY, keys.ACTION_CHUNK_KEY):
            if dataset.data[key].shape[1:] != first.data[key].shape[1:]:
                raise ValueError(f"{key} is {tuple(dataset.data[key].shape[1:])} per row in {dataset.meta.get('task')} but "
                                 f"{tuple(first.data[key].shape[1:])} in {first.meta.get('task')}: one policy needs one layout")
        if dataset.meta.get("proprio") != first.meta.get("proprio"):
            raise ValueError(f"proprio entries differ: {dataset.meta.get('proprio')} against {first.meta.get('proprio')}")
    instructions = list(dict.fromkeys(text for _, phrasings in parts for text in phrasings))
    rows, episodes = [], 0
    for dataset, phrasings in parts:
        ids = instruction_ids(list(phrasings), instructions)
        data = dataset.data.clone(recurse=False)
        data[keys.INSTRUCTION_ID_KEY] = ids[data["episode"] % len(ids)]
        data["episode"] = data["episode"] + episodes  # episode numbers stay unique across the parts
        episodes += len(dataset.seeds)
        rows.append(data)
    data = torch.cat(rows) if len(rows) > 1 else rows[0]
    stats = {}
    for name, count in (("state", lambda d: d.data.shape[0]), ("action", lambda d: d.meta["num_steps"])):
        stats.update(_combined_statistics(name, [(count(d), d.stats[f"{name}_mean"], d.stats[f"{name}_std"]) for d, _ in parts]))
    seeds = sorted({s for dataset, _ in parts for s in dataset.seeds})
    # what every part shares (image size, proprio, stride...); each part's own meta under "parts"
    shared = {k: v for k, v in first.meta.items() if all(d.meta.get(k) == v for d, _ in parts)}
    meta = {**shared, "tasks": [d.meta.get("task") for d, _ in parts], "parts": [dict(d.meta) for d, _ in parts],
            "num_demos": episodes, "num_frames": data.shape[0], "num_steps": sum(d.meta["num_steps"] for d, _ in parts)}
    return DemoDataset(data=data, instruction=instructions[0], stats=stats, seeds=seeds, meta=meta, instructions=instructions)


def _combined_statistics(name: str, parts: Sequence[tuple[int, torch.Tensor, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Mean and (unbiased) std of the union of groups given as (count, mean, std): the pooled
    variance, sum((n_i - 1) s_i^2 + n_i (m_i - m)^2) / (N - 1)."""
    total = sum(n for n, _, _ in parts)
    mean = sum(n * m for n, m, _ in parts) / total
    squares = sum((n - 1) * s.pow(2) + n * (m - mean).pow(2) for n, m, s in parts)
    return {f"{name}_mean": mean, f"{name}_std": (squares / max(total - 1, 1)).sqrt()}


def build_demo_dataset(spec: DemoDatasetSpec, data_dir: str | os.PathLike, num_procs: int = 2) -> Path:
    """The cache directory for ``spec`` under ``data_dir``, built if missing (with progress)."""
    if spec.source in READ_SOURCES:
        raise ValueError(f"data.source={spec.source}: the demos are read from their dataset "
                         f"(crl.data.{spec.source}.load_{spec.source}_dataset), not built into a cache")
    data_dir = Path(data_dir)
    final = data_dir / spec.key
    if (final / META_FILE).is_file():
        print(f"[crl.data] reusing demo cache {final}", flush=True)
        return final
    larger = find_larger_cache(spec, data_dir)
    if larger is not None:  # load_demo_dataset(..., num_demos=spec.num_demos) takes its first demos
        print(f"[crl.data] reusing the first {spec.num_demos} demos of the demo cache {larger}", flush=True)
        return larger
    data_dir.mkdir(parents=True, exist_ok=True)
    clear_partial_builds(data_dir, spec.key)
    work = data_dir / f".partial-{spec.key}-{os.getpid()}"
    work.mkdir()
    try:
        return _build(spec, work, final, num_procs)
    except Exception:  # bad input or a failed tool: nothing half-made stays (an interrupt leaves it for inspection)
        shutil.rmtree(work, ignore_errors=True)
        raise


class StartMismatch(ValueError):
    """Recorded demos start where this env's robot never does: a robot of the same kinematics that the task resets
    elsewhere (ManiSkill's table scenes start ``panda_wristcam`` with its hand turned by 90 degrees from ``panda``)."""


def _build(spec: DemoDatasetSpec, work: Path, final: Path, num_procs: int, same_kinematics: bool = True,
           refused: str | None = None) -> Path:
    timings = {}
    task = get_task(spec.task, control_mode=spec.control_mode, cameras=spec.cameras, robot_uids=spec.robot_uids,
                    camera_views=spec.camera_views)

    recorded = find_recorded_trajectories(spec, final.parent, same_kinematics=same_kinematics)
    if recorded is not None:  # the same demos rendered another way: the expert's (or planner's) work is done
        start = time.perf_counter()
        print(f"[crl.data] rendering the recorded trajectories of {recorded} at {spec.image_size} px, frame stride "
              f"{spec.frame_stride} (no demo is planned again)", flush=True)
        converted = _copy_trajectories(recorded / TRAJECTORIES, work / "source")
        timings["copy_s"] = time.perf_counter() - start
        seeds = _unique_by_seed(demo_seeds(converted))
    elif spec.demo_path:
        start = time.perf_counter()
        source = _copy_trajectories(Path(spec.demo_path), work / "source")
        timings["plan_s"] = time.perf_counter() - start
        start = time.perf_counter()
        converted = convert_demos(source, spec.control_mode, num_procs=num_procs)
        timings["convert_s"] = time.perf_counter() - start
        seeds = _unique_by_seed(demo_seeds(converted))
    elif spec.source == "expert":  # acts in the control mode: nothing to convert
        start = time.perf_counter()
        converted = expert_demos(task, spec.num_demos, work / "expert", num_procs=num_procs, noise=spec.expert_noise,
                                 detour=spec.expert_detour)
        timings["expert_s"] = time.perf_counter() - start
        seeds = demo_seeds(converted)
    else:
        converted, seeds = _plan_and_convert(task, spec, work, num_procs, timings)
    chosen = sorted(seeds, key=lambda k: int(k.split("_")[1]))[: spec.num_demos]
    if not chosen:
        raise RuntimeError(f"no demo of {spec.demo_path or spec.task} converted to {spec.control_mode}")

    start = time.perf_counter()
    try:  # another robot's recording (renamed to this one): each episode's start checked against this robot's reset
        frames, episodes, state_layout = _render(converted, chosen, seeds, spec, num_procs)
    except StartMismatch as error:
        if recorded is None:  # the user's file or the planner's: nothing else to fall back on
            fix = (f"record data.demo_path={spec.demo_path} with {spec.robot_uids}" if spec.demo_path else
                   f"ManiSkill's motion planner plans with the task's own robot; data.source=expert acts with {spec.robot_uids}")
            raise StartMismatch(f"{error}: its demos would not start where evaluation does ({fix}, or leave "
                                f"env.robot_uids at the recording's)") from None
        mismatch = str(error)
    else:
        mismatch = None
    if mismatch is not None:  # outside the handler: the retry's own errors are not "during" this one
        print(f"[crl.data] not reusing {recorded}: {mismatch}; looking for demos of {spec.robot_uids} itself", flush=True)
        shutil.rmtree(work / "source", ignore_errors=True)
        return _build(spec, work, final, num_procs, same_kinematics=False, refused=str(recorded))
    timings["render_s"] = time.perf_counter() - start
    frames.memmap(work / FRAMES_DIR)
    episodes.memmap(work / EPISODES_DIR)
    meta = {
        "spec": asdict(spec),
        "instruction": task.instruction,
        "seeds": [seeds[k] for k in chosen],
        "num_frames": frames.shape[0],
        "num_steps": int(episodes["length"].sum()),
        "state_layout": state_layout,  # the cached state's entries in order: [{"path": "agent/qpos", "size": 9}, ...]
        "timings": timings,
        **({"trajectories_from": str(recorded)} if recorded is not None else {}),
        **({"refused_trajectories": refused} if refused is not None else {}),  # another robot's, which start elsewhere
    }
    (work / META_FILE).write_text(json.dumps(meta, indent=2))
    # the converted trajectories stay, as the full-rate record (every step's action and state)
    os.replace(converted, work / TRAJECTORIES)
    os.replace(converted.with_suffix(".json"), (work / TRAJECTORIES).with_suffix(".json"))
    for scratch in ("planned", "source", "expert"):
        shutil.rmtree(work / scratch, ignore_errors=True)
    if (final / META_FILE).is_file():  # a concurrent build finished first
        shutil.rmtree(work, ignore_errors=True)
    else:
        if final.exists():  # incomplete: never taken for a cache
            shutil.rmtree(final, ignore_errors=True)
        os.replace(work, final)
    print(f"[crl.data] demo cache ready: {final} ({meta['num_frames']} frames, {timings})", flush=True)
    return final


#: the spec fields that only change how recorded trajectories are rendered, not which trajectories they are
RENDER_FIELDS = ("image_size", "frame_stride", "cameras", "camera_views")
#: robots that are one kinematic chain with other cameras mounted, by the robot they move as: a trajectory recorded
#: with one renders with the other (the state dict's articulation is renamed: ``_match_robot_names``)
SAME_KINEMATICS = {"panda_wristcam": "panda"}


def kinematic_robots(robot_uids: str | tuple[str, ...] | list | None):
    """A single robot replaced by the one it moves as (:data:`SAME_KINEMATICS`); several robots unchanged (their state
    entries are named by robot, ``agent/panda_wristcam-0/qpos``, so another robot's recording does not render)."""
    return SAME_KINEMATICS.get(robot_uids, robot_uids) if isinstance(robot_uids, str) else robot_uids


def _smallest_cache(spec: DemoDatasetSpec, data_dir: str | os.PathLike, ignored: tuple[str, ...],
                    at_least: int, holding: str = META_FILE, same_kinematics: bool = False) -> Path | None:
    """The complete cache under ``data_dir`` with the fewest demos (at least ``at_least``) whose spec equals
    ``spec`` in every field but ``num_demos`` and ``ignored`` (and, with ``same_kinematics``, whose robot moves
    as ``spec``'s: :data:`SAME_KINEMATICS`; ``spec``'s own robot first), and which holds the file ``holding``;
    caches of ``demo_path`` files never count."""
    if spec.demo_path:
        return None

    def comparable(fields: dict) -> dict:  # as JSON has it (tuples become lists), num_demos and ignored aside
        kept = {k: v for k, v in fields.items() if k not in ("num_demos", *ignored)}
        if same_kinematics:
            kept["robot_uids"] = kinematic_robots(kept["robot_uids"])
        return json.loads(json.dumps(kept))

    fields = asdict(spec)
    wanted, found = comparable(fields), []
    for meta_file in Path(data_dir).glob(f"{spec.task}-*demos-*/{META_FILE}"):
        cached = json.loads(meta_file.read_text())["spec"]
        if cached.get("demo_path") or cached.get("task") != spec.task or not (meta_file.parent / holding).is_file():
            continue
        # the spec as it would be today: a cache from before a field existed gets that field's default,
        # and one from before demo sources was planned
        cached = asdict(DemoDatasetSpec(**{"source": "planner", **{k: v for k, v in cached.items() if k in fields}}))
        if cached["num_demos"] >= at_least and comparable(cached) == wanted:
            found.append((cached["robot_uids"] != fields["robot_uids"], cached["num_demos"], str(meta_file.parent)))
    return Path(min(found)[-1]) if found else None


def _copy_trajectories(path: Path, into: Path) -> Path:
    """A ManiSkill trajectory file and its ``.json`` sidecar copied into the new folder ``into``: the copy's path."""
    into.mkdir()
    copy = into / path.name
    shutil.copy(path, copy)
    shutil.copy(path.with_suffix(".json"), copy.with_suffix(".json"))
    return copy


def find_larger_cache(spec: DemoDatasetSpec, data_dir: str | os.PathLike) -> Path | None:
    """The smallest complete cache under ``data_dir`` that differs from ``spec`` only by holding
    more planned demos (its first ``spec.num_demos`` are a ``spec.num_demos``-demo dataset), or ``None``.
    Caches of your own ``demo_path`` files are never substituted."""
    return _smallest_cache(spec, data_dir, ignored=(), at_least=spec.num_demos + 1)


def find_recorded_trajectories(spec: DemoDatasetSpec, data_dir: str | os.PathLike, same_kinematics: bool = True) -> Path | None:
    """A complete cache under ``data_dir`` that recorded ``spec``'s demos (at least as many, the same task,
    source and control) but rendered them another way (:data:`RENDER_FIELDS`: image size, frame stride,
    cameras, views; or, with ``same_kinematics``, with a robot that moves as this one, e.g. ``panda`` for
    ``panda_wristcam``'s wrist camera, where no cache of this robot serves), or ``None``. Its ``trajectories.h5``
    holds every step's action and simulator state, so a build for ``spec`` renders those instead of running the
    expert or the planner again."""
    return _smallest_cache(spec, data_dir, ignored=RENDER_FIELDS, at_least=spec.num_demos, holding=TRAJECTORIES,
                           same_kinematics=same_kinematics)


def clear_partial_builds(data_dir: Path, key: str) -> list[Path]:
    """Remove what interrupted builds of ``key`` left in ``data_dir``; returns what was removed."""
    stale = sorted(Path(data_dir).glob(f".partial-{key}-*"))
    for path in stale:
        shutil.rmtree(path, ignore_errors=True)
    return stale


def _check_trajectory_file(path: Path) -> None:
    """A ManiSkill trajectory file and its ``.json`` sidecar, readable: refused here, naming the file,
    rather than deep inside ManiSkill's conversion."""
    if not path.is_file():
        raise FileNotFoundError(f"data.demo_path={path} does not exist (expected a ManiSkill .h5 trajectory file)")
    sidecar = path.with_suffix(".json")
    if not sidecar.is_file():
        raise FileNotFoundError(f"data.demo_path={path} has no {sidecar.name} beside it: ManiSkill writes one with every "
                                "trajectory file (env settings and episode seeds), and conversion needs it")
    import h5py

    try:
        with h5py.File(path, "r") as f:
            episodes = [k for k in f if k.startswith("traj_")]
    except OSError as error:
        raise ValueError(f"data.demo_path={path} is not a readable HDF5 file (truncated or corrupt?): {error}") from None
    try:
        json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{sidecar} is not valid JSON: {error}") from None
    if not episodes:
        raise ValueError(f"data.demo_path={path} holds no episodes (no traj_<n> groups)")


def statistics(name: str, rows: torch.Tensor) -> dict[str, torch.Tensor]:
    """``{name}_mean`` and ``{name}_std`` over the rows of ``rows`` (N, D). One row has no spread:
    its std is 0 (the policy floors it), not the unbiased estimator's NaN."""
    return {f"{name}_mean": rows.mean(0), f"{name}_std": rows.std(0, correction=int(len(rows) > 1))}


def load_demo_dataset(cache: str | os.PathLike, chunk_size: int, proprio: Sequence[str] | None = None,
                      num_demos: int | None = None) -> DemoDataset:
    """Training rows with ``chunk_size``-step action chunks (TorchRL ``ActionChunkTransform``).

    ``proprio`` names the state entries to keep (:class:`crl.envs.tasks.TaskSpec.proprio`; the
    cache holds all of them); ``None`` keeps all. ``num_demos`` keeps at most the cache's first
    demos (``None``: all), so a larger cache serves a smaller request (:func:`find_larger_cache`).
    """
    cache = Path(cache)
    if not (cache / META_FILE).is_file():
        raise FileNotFoundError(f"no complete demo cache at {cache} (missing {META_FILE})")
    meta = json.loads((cache / META_FILE).read_text())
    frames = TensorDict.load_memmap(cache / FRAMES_DIR)
    episodes = TensorDict.load_memmap(cache / EPISODES_DIR)
    return demo_rows(frames, episodes, meta, chunk_size, proprio=proprio, num_demos=num_demos, source=cache)


def demo_rows(frames: TensorDict, episodes: TensorDict, meta: dict, chunk_size: int, proprio: Sequence[str] | None = None,
              num_demos: int | None = None, source: str | os.PathLike = "the demos") -> DemoDataset:
    """Training rows from demos in the cache's layout: ``frames`` ``[M]`` (``observation.image.<cam>``,
    ``observation.state``, ``episode``, ``step``, optionally ``instruction_id``), ``episodes`` ``[E]`` (every step's
    ``action`` ``[E, T, A]`` zero-padded, ``length``) and ``meta`` (``meta.json``'s entries: ``spec``, ``instruction``,
    ``seeds``, ``num_steps``, optionally ``state_layout`` and ``instructions``), as :func:`load_demo_dataset` reads
    them from a cache, :func:`crl.data.lerobot.load_lerobot_dataset` from a LeRobot dataset and
    :func:`crl.data.rlds.load_rlds_dataset` from an RLDS one, so all make rows alike: chunk targets and
    ``action_is_pad`` from TorchRL's ``ActionChunkTransform`` over each episode's actions. ``source`` names the demos
    in errors."""
    from torchrl.envs.transforms import ActionChunkTransform

    if num_demos is not None and num_demos < 1:
        raise ValueError(f"num_demos={num_demos} must be >= 1 (or None for every demo of {source})")
    if num_demos is not None and num_demos < episodes.shape[0]:
        episodes, frames = episodes[:num_demos], frames[frames["episode"] < num_demos]
        meta = {**meta, "seeds": meta["seeds"][:num_demos], "num_frames": frames.shape[0],
                "num_steps": int(episodes["length"].sum()), **({"num_demos": num_demos} if "num_demos" in meta else {})}
    kept, columns, state_columns = _state_columns(meta, proprio, source)
    chunker = ActionChunkTransform(chunk_size)
    chunks, pads = [], []
    for i in range(episodes.shape[0]):
        length = int(episodes["length"][i])
        steps = TensorDict({keys.ACTION_KEY: episodes[keys.ACTION_KEY][i, :length]}, batch_size=[length])
        steps = chunker(steps)  # chunk [T, H, A], action_is_pad [T, H]: pads repeat the last action
        chunks.append(steps[keys.ACTION_CHUNK_KEY])
        pads.append(steps[keys.ACTION_IS_PAD_KEY])
    episode, step = frames["episode"], frames["step"]
    chunk = torch.stack([chunks[e][t] for e, t in zip(episode.tolist(), step.tolist())])
    is_pad = torch.stack([pads[e][t] for e, t in zip(episode.tolist(), step.tolist())])
    data = frames.clone(recurse=False)
    if columns is not None:
        data[keys.STATE_KEY] = frames[keys.STATE_KEY][:, columns]
    data[keys.ACTION_CHUNK_KEY] = chunk
    data[keys.ACTION_IS_PAD_KEY] = is_pad
    all_actions = torch.cat([episodes[keys.ACTION_KEY][i, : int(n)] for i, n in enumerate(episodes["length"])])
    state = data[keys.STATE_KEY]
    stats = {**statistics("state", state), **statistics("action", all_actions)}
    if kept is not None:  # the entry names the rows hold, for the policy config, and each name's columns of the state
        meta = {**meta, "proprio": list(state_columns), "state_columns": state_columns}
    meta = {**meta, "task": meta["spec"]["task"]}
    return DemoDataset(data=data, instruction=meta["instruction"], stats=stats, seeds=meta["seeds"], meta=meta,
                       instructions=list(meta.get("instructions", [])))


def _state_columns(meta: dict, proprio: Sequence[str] | None, cache) -> tuple[list | None, list[int] | None, dict | None]:
    """The cached state entries the ``proprio`` names select (``None`` for a cache without a
    layout), their column indices in the cached state (``None``: all columns), and each selected
    name's columns in the state the rows keep (a name of two arms, e.g. qpos of panda-0 and panda-1,
    owns both arms' columns)."""
    if "state_layout" not in meta:
        if proprio is not None:
            raise ValueError(f"the demo cache {cache} predates per-entry proprio selection (no state_layout in its "
                             f"{META_FILE}); delete it and the next run rebuilds it")
        return None, None, None
    from crl.envs.maniskill import select_state_entries

    layout = [tuple(entry["path"].split("/")) for entry in meta["state_layout"]]
    columns_of, offset = {}, 0
    for path, entry in zip(layout, meta["state_layout"]):
        columns_of[path], offset = range(offset, offset + entry["size"]), offset + entry["size"]
    kept = select_state_entries(layout, proprio)
    selected = [i for path in kept for i in columns_of[path]]
    state_columns: dict[str, list[int]] = {}
    for position, name in enumerate(path[-1] for path in kept for _ in columns_of[path]):  # each kept column's entry
        state_columns.setdefault(name, []).append(position)
    return kept, (None if proprio is None else selected), state_columns


def _plan_and_convert(task, spec: DemoDatasetSpec, work: Path, num_procs: int, timings: dict, attempts: int = 3):
    """Plan and convert until ``spec.num_demos`` distinct demos survive conversion.

    Some conversions fail (a controller cannot track every planned motion), and the planner always
    starts from seed 0, so a retry plans a larger superset rather than topping up.
    """
    request = spec.num_demos
    for attempt in range(attempts):
        shutil.rmtree(work / "planned", ignore_errors=True)
        start = time.perf_counter()
        source = plan_demos(task, request, work / "planned", num_procs=num_procs)
        timings["plan_s"] = timings.get("plan_s", 0.0) + time.perf_counter() - start
        start = time.perf_counter()
        converted = convert_demos(source, spec.control_mode, num_procs=num_procs)
        timings["convert_s"] = timings.get("convert_s", 0.0) + time.perf_counter() - start
        seeds = _unique_by_seed(demo_seeds(converted))
        if len(seeds) >= spec.num_demos:
            return converted, seeds
        survived = max(len(seeds), 1) / request
        print(f"[crl.data] {len(seeds)} of {request} planned demos converted to {spec.control_mode}; planning more", flush=True)
        request = int(spec.num_demos / survived * 1.2) + 2
    raise RuntimeError(
        f"got {len(seeds)} usable demos of {spec.task} after {attempts} attempts, fewer than data.num_demos={spec.num_demos}: "
        f"ManiSkill's conversion to {spec.control_mode} fails for most of them; try another env.control_mode"
    )


def _unique_by_seed(seeds: dict[str, int]) -> dict[str, int]:
    """Keep the first trajectory of each episode seed (planner processes can overlap)."""
    seen, out = set(), {}
    for traj in sorted(seeds, key=lambda k: int(k.split("_")[1])):
        if seeds[traj] not in seen:
            seen.add(seeds[traj])
            out[traj] = seeds[traj]
    return out


# -- rendering, in worker processes -----------------------------------------------------------

_ENV = None


def _init_worker(spec_fields: dict) -> None:
    global _ENV
    import warnings

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    from crl.envs import ManiSkillEnv

    spec = DemoDatasetSpec(**spec_fields)
    _ENV = ManiSkillEnv(spec.task, image_size=spec.image_size, cameras=spec.cameras, control_mode=spec.control_mode,
                        robot_uids=spec.robot_uids, camera_views=spec.camera_views)


def _render_episode(job: tuple[str, str, int, int]) -> dict:
    """Frames, proprio and actions of one converted trajectory, rendered at its recorded states.

    The renderer is first reset with the episode's seed: a task may draw at reset what no state
    dict holds (PegInsertionSide builds a peg and a box of new sizes, with the hole elsewhere in
    the box, at every reset), and without it those frames showed the renderer's own scene.
    """
    import h5py

    path, traj, stride, seed = job
    _ENV.set_seed(seed)
    _ENV.reset()
    with h5py.File(path, "r") as f:
        group = f[traj]
        actions = torch.from_numpy(group["actions"][:]).float()  # (T, A)
        steps = list(range(0, actions.shape[0], stride))
        obs = group["obs"]
        # every observed entry is cached; load_demo_dataset picks the policy's proprio entries
        entries = [torch.from_numpy(obs["/".join(p)][:]).float().reshape(actions.shape[0] + 1, -1) for p in _ENV.full_state_layout]
        layout = [{"path": "/".join(p), "size": e.shape[-1]} for p, e in zip(_ENV.full_state_layout, entries)]
        state = torch.cat(entries, dim=-1)[steps]
        env_states = {kind: {name: torch.from_numpy(v[:]) for name, v in group["env_states"][kind].items()}
                      for kind in group["env_states"]}
    env_states, recorded_by = _match_robot_names(env_states, _ENV)
    if recorded_by is not None:  # another robot's recording: its start must be this one's (StartMismatch)
        _check_start(env_states, _ENV, seed, recorded_by)
    images: dict[str, list] = {c: [] for c in _ENV.cameras}
    for t in steps:
        frame = _ENV.observe_state({kind: {n: v[t : t + 1] for n, v in d.items()} for kind, d in env_states.items()})
        for c in _ENV.cameras:
            images[c].append(frame["observation", "image", c])
    return {"actions": actions, "steps": torch.tensor(steps), "state": state, "state_layout": layout,
            "images": {c: torch.stack(v) for c, v in images.items()}}


def _check_start(env_states: dict, env, seed: int, recorded_by: str) -> None:
    """The recorded first state of every articulation equals the env's at its reset with ``seed``, or
    :class:`StartMismatch` (naming ``recorded_by``, the robot whose recording was renamed to the env's)."""
    at_reset = env._env.unwrapped.get_state_dict()["articulations"]
    for name, recorded in env_states["articulations"].items():
        here = torch.as_tensor(at_reset[name]).reshape(-1).float()
        there = torch.as_tensor(recorded[0]).reshape(-1).float()
        if here.shape != there.shape or not torch.allclose(here, there, atol=1e-4):
            gap = (here - there).abs().max().item() if here.shape == there.shape else float("nan")
            raise StartMismatch(f"{env.task.env_id} resets {name} elsewhere than the recorded demos start (seed {seed}, "
                                f"largest state difference {gap:.3f}; recorded by {recorded_by})")


def _match_robot_names(env_states: dict, env) -> tuple[dict, str | None]:
    """Rename a recorded robot articulation to the env's (e.g. ``panda_wristcam`` -> ``panda``:
    same kinematics, one camera mount more), so demos recorded by one render in the other's env;
    returns the states and the recorded robot's name where one was renamed (else ``None``)."""
    expected = set(env._env.unwrapped.get_state_dict()["articulations"])
    recorded = env_states.get("articulations", {})
    missing, extra = sorted(expected - set(recorded)), sorted(set(recorded) - expected)
    if len(missing) == len(extra) == 1:
        recorded = dict(recorded)
        recorded[missing[0]] = recorded.pop(extra[0])
        return {**env_states, "articulations": recorded}, extra[0]
    if missing:
        raise ValueError(f"demo states have articulations {sorted(recorded)}; the env has {sorted(expected)}")
    return env_states, None


def _render(converted: Path, trajs: list[str], seeds: dict[str, int], spec: DemoDatasetSpec,
            num_procs: int) -> tuple[TensorDict, TensorDict, list]:
    jobs = [(str(converted), t, spec.frame_stride, seeds[t]) for t in trajs]
    results = []
    with spawn_pool(max(1, num_procs), initializer=_init_worker, initargs=(asdict(spec),)) as pool:
        for result in tqdm(pool.imap(_render_episode, jobs), total=len(jobs), desc=f"rendering {spec.task} demo frames"):
            results.append(result)
    lengths = torch.tensor([r["actions"].shape[0] for r in results])
    actions = torch.zeros(len(results), int(lengths.max()), results[0]["actions"].shape[-1])
    for i, r in enumerate(results):
        actions[i, : r["actions"].shape[0]] = r["actions"]
    episodes = TensorDict({keys.ACTION_KEY: actions, "length": lengths}, batch_size=[len(results)])
    frames = TensorDict(
        {
            keys.OBSERVATION_KEY: {
                "image": {c: torch.cat([r["images"][c] for r in results]) for c in spec.cameras},
                "state": torch.cat([r["state"] for r in results]),
            },
            "episode": torch.cat([torch.full((len(r["steps"]),), i) for i, r in enumerate(results)]),
            "step": torch.cat([r["steps"] for r in results]),
        },
        batch_size=[sum(len(r["steps"]) for r in results)],
    )
    return frames, episodes, results[0]["state_layout"]
