"""The LeRobot dataset format, v3.0, as ``lerobot`` 0.4.4 writes it, read and written with pyarrow alone.

A dataset directory::

    meta/info.json                              codebase_version, fps, features (dtype, shape, names), totals, splits,
                                                the data and video path templates
    meta/stats.json                             per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet                          the task strings (a pandas index) and their task_index
    meta/episodes/chunk-000/file-000.parquet    per episode: tasks, length, where its rows are, its own stats
    data/chunk-000/file-000.parquet             per frame: every feature, then timestamp, frame_index,
                                                episode_index, index (over the dataset), task_index

Why by hand: the ``lerobot`` package pins ``torch<2.11`` and ``huggingface-hub<0.36``, and its standalone
``lerobot-dataset`` pulls numpy 2 and that hub, so neither installs beside crl's pins (``docs/datasets.md``). What
is written here is what ``LeRobotDataset.create / add_frame / save_episode / finalize`` writes, checked against a
dataset lerobot 0.4.4 wrote itself (``tests/fixtures/lerobot``): the same schema, the ``huggingface`` schema
metadata ``datasets`` takes the features from, images as PNG bytes in ``struct<bytes, path>``, one row group per
episode, snappy; the tasks table with the pandas metadata ``pandas.read_parquet`` rebuilds its index from.
Statistics are exact where lerobot's are a histogram's estimate (its quantiles) or a sample's (its image stats).
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CODEBASE_VERSION", "INFO_PATH", "STATS_PATH", "TASKS_PATH", "DATA_PATH", "EPISODES_PATH", "INDEX_FEATURES",
           "Episode", "write_dataset", "read_info", "read_table", "read_tasks", "data_files", "column_array", "decode_png"]

CODEBASE_VERSION = "v3.0"
INFO_PATH, STATS_PATH, TASKS_PATH = "meta/info.json", "meta/stats.json", "meta/tasks.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CHUNKS_SIZE, DATA_FILE_MB, VIDEO_FILE_MB = 1000, 100, 200  # lerobot's defaults: files per chunk, MB per file
#: the columns every LeRobot dataset has, after its own features (lerobot's DEFAULT_FEATURES, in its order)
INDEX_FEATURES = {name: {"dtype": dtype, "shape": [1], "names": None} for name, dtype in
                  (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"), ("index", "int64"),
                   ("task_index", "int64"))}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


@dataclass
class Episode:
    """One episode's rows: ``columns`` maps each feature to an array ``[T, ...]`` (images uint8 ``[T, H, W, 3]``, a
    shape ``[1]`` feature ``[T]``); ``task_index`` ``[T]`` indexes the dataset's tasks."""

    columns: dict[str, np.ndarray]
    task_index: np.ndarray


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError("LeRobot datasets are parquet files: pip install -e '.[lerobot]' (pyarrow<26, which reads "
                          "with numpy<2)") from None
    return pa, pq


def _hf_feature(feature: Mapping) -> dict:
    """The ``datasets`` feature of a LeRobot one, as the parquet schema metadata has it (datasets 4: ``List``)."""
    if feature["dtype"] == "image":
        return {"_type": "Image"}
    if list(feature["shape"]) == [1]:
        return {"dtype": feature["dtype"], "_type": "Value"}
    if len(feature["shape"]) == 1:
        return {"feature": {"dtype": feature["dtype"], "_type": "Value"}, "length": int(feature["shape"][0]), "_type": "List"}
    raise ValueError(f"feature {feature}: crl writes images, vectors and scalars (lerobot's Array2D+ types are not written)")


def _arrow_column(feature: Mapping, values: np.ndarray, frame_index: np.ndarray):
    pa, _ = _pa()
    if feature["dtype"] == "image":  # PNG bytes, named as lerobot names its temporary frame files
        data = [encode_png(image) for image in values]
        paths = [f"frame-{int(i):06d}.png" for i in frame_index]
        return pa.StructArray.from_arrays([pa.array(data, pa.binary()), pa.array(paths, pa.string())], names=["bytes", "path"])
    values = np.ascontiguousarray(values, dtype=feature["dtype"])
    if list(feature["shape"]) == [1]:
        return pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), int(feature["shape"][0]))


def encode_png(image: np.ndarray) -> bytes:
    """``[H, W, 3]`` uint8 as PNG (lossless; lerobot's level for image features, 6)."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", compress_level=6)
    return buffer.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    """PNG (or any image PIL reads) bytes as ``[H, W, 3]`` uint8."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def feature_stats(values: np.ndarray, image: bool) -> dict[str, np.ndarray]:
    """lerobot's statistics of one feature over rows ``[T, ...]``: per column, or per channel ``[3, 1, 1]`` in [0, 1]
    for images ``[T, H, W, 3]``; ``count`` ``[1]``: the rows."""
    if image:
        values = values.transpose(0, 3, 1, 2) / 255.0  # [T, 3, H, W]
        axis, keep = (0, 2, 3), True
    else:
        values = values.reshape(len(values), -1)
        axis, keep = 0, False
    stats = {"min": values.min(axis=axis, keepdims=keep), "max": values.max(axis=axis, keepdims=keep),
             "mean": values.mean(axis=axis, keepdims=keep, dtype=np.float64), "std": values.std(axis=axis, keepdims=keep, dtype=np.float64)}
    if image:  # lerobot keeps [3, 1, 1] per channel
        stats = {k: v[0] for k, v in stats.items()}
    stats["count"] = np.array([len(values)])  # lerobot's order: min, max, mean, std, count, then the quantiles
    for name, q in QUANTILES.items():
        quantile = np.quantile(values, q, axis=axis, keepdims=keep)
        stats[name] = quantile[0] if image else quantile
    return stats


def aggregate_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Episodes' statistics pooled as lerobot pools them (``aggregate_feature_stats``): min and max, count-weighted
    means and quantiles, the pooled population variance."""
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
    weights = counts / counts.sum()
    shaped = lambda w, v: w.reshape(-1, *([1] * (v.ndim - 1)))  # noqa: E731
    means = np.stack([p["mean"] for p in parts])
    mean = (shaped(weights, means) * means).sum(0)
    variance = (shaped(weights, means) * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {"min": np.min(np.stack([p["min"] for p in parts]), 0), "max": np.max(np.stack([p["max"] for p in parts]), 0),
           "mean": mean, "std": np.sqrt(variance), "count": np.array([int(counts.sum())])}
    for name in QUANTILES:
        values = np.stack([p[name] for p in parts])
        out[name] = (shaped(weights, values) * values).sum(0)
    return out


def _listed(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {feature: {k: v.tolist() for k, v in s.items()} for feature, s in stats.items()}


def write_dataset(root: str | Path, features: Mapping[str, Mapping], episodes: Iterable[Episode], *, fps: float,
                  tasks: list[str], robot_type: str | None = None) -> dict:
    """A LeRobot v3.0 dataset of ``episodes`` in the new directory ``root``; returns its ``info.json``.

    ``features``: the dataset's own features (``{"dtype": "image" | "float32" | "int64" ..., "shape": [...],
    "names": [...] | None}``; images ``[H, W, 3]``), in column order; the index columns follow. ``tasks``: the
    task strings ``task_index`` numbers. Data files roll over at lerobot's 100 MB, each episode one row group.
    """
    pa, pq = _pa()
    root = Path(root)
    features = {**{k: dict(v) for k, v in features.items()}, **INDEX_FEATURES}
    for name in features:
        if "/" in name:
            raise ValueError(f"feature name {name!r}: LeRobot feature names have no '/'")
    hf = json.dumps({"info": {"features": {k: _hf_feature(v) for k, v in features.items()}}})
    schema = None
    writer, location, file_bytes = None, (0, 0), 0
    rows = []  # per episode: its meta/episodes row
    all_stats: list[dict] = []
    total = 0
    for number, episode in enumerate(episodes):
        length = len(episode.task_index)
        frame_index = np.arange(length)
        columns = {**episode.columns, "timestamp": (frame_index / fps).astype(np.float32), "frame_index": frame_index,
                   "episode_index": np.full(length, number), "index": np.arange(total, total + length),
                   "task_index": np.asarray(episode.task_index, dtype=np.int64)}
        missing = sorted(set(features) - set(columns))
        if missing:
            raise ValueError(f"episode {number} has no {missing}")
        arrays = [_arrow_column(features[name], columns[name], frame_index) for name in features]
        if schema is None:
            schema = pa.schema([pa.field(name, array.type) for name, array in zip(features, arrays)], metadata={"huggingface": hf})
        table = pa.Table.from_arrays(arrays, schema=schema)
        if writer is not None and file_bytes + table.nbytes > DATA_FILE_MB * 2**20:  # lerobot's next file
            writer.close()
            writer, file_bytes = None, 0
            chunk, file = location
            location = (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)
        if writer is None:
            path = root / DATA_PATH.format(chunk_index=location[0], file_index=location[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            # lerobot's settings, plus page checksums (an optional field of the format, which readers skip unless asked):
            # read_table verifies them, so a crl export corrupted inside a page is refused, not read as other numbers
            writer = pq.ParquetWriter(path, schema=schema, compression="snappy", use_dictionary=True, write_page_checksum=True)
        writer.write_table(table)
        file_bytes += table.nbytes
        stats = {name: feature_stats(columns[name], features[name]["dtype"] == "image") for name in features}
        all_stats.append(stats)
        episode_tasks = [tasks[i] for i in dict.fromkeys(columns["task_index"].tolist())]
        rows.append({"episode_index": number, "tasks": episode_tasks, "length": length,
                     "data/chunk_index": location[0], "data/file_index": location[1],
                     "dataset_from_index": total, "dataset_to_index": total + length,
                     **{f"stats/{name}/{k}": v.tolist() for name, s in stats.items() for k, v in s.items()},
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        total += length
    if writer is None:
        raise ValueError("no episode to write")
    writer.close()
    # per-episode metadata as lerobot writes it: pyarrow's own types from Python lists (one file: lerobot rolls
    # these over at 100 MB too, a size of many thousands of episodes)
    episodes_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes_path, compression="snappy", use_dictionary=True)
    _write_tasks(root / TASKS_PATH, tasks)
    stats = {name: aggregate_stats([s[name] for s in all_stats]) for name in features}
    (root / STATS_PATH).write_text(json.dumps(_listed(stats), indent=4))
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(rows), "total_frames": total,
            "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps, "splits": {"train": f"0:{len(rows)}"}, "data_path": DATA_PATH,
            "video_path": None, "features": features}
    (root / INFO_PATH).write_text(json.dumps(info, indent=4, ensure_ascii=False))
    return info


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as ``pandas.DataFrame({"task_index": ...}, index=tasks).to_parquet`` writes it: the
    index as ``__index_level_0__`` and the pandas metadata that makes ``pd.read_parquet`` restore it (no pandas here)."""
    pa, pq = _pa()
    pandas = {"index_columns": ["__index_level_0__"],
              "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str",
                                  "metadata": {"encoding": "UTF-8"}}],
              "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                           "metadata": None},
                          {"name": None, "field_name": "__index_level_0__", "pandas_type": "object", "numpy_type": "str",
                           "metadata": None}],
              "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "__index_level_0__": pa.array(tasks, pa.large_string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas)}), path)


def read_info(root: str | Path, what: str = "the dataset") -> dict:
    """``meta/info.json`` of the LeRobot dataset ``root``: a missing or unreadable one, or another format version
    than v3.0, is an error naming ``what`` (e.g. ``data.path=DIR``)."""
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no {INFO_PATH} in {root}; expected a LeRobot dataset directory (v3.0: {INFO_PATH}, "
                                f"{DATA_PATH.format(chunk_index=0, file_index=0)}, ...)")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{what}: {path} is not valid JSON (truncated or corrupt?): {error}") from None
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        hint = (" (lerobot converts v2.1 datasets: python -m lerobot.datasets.v30.convert_dataset_v21_to_v30)"
                if str(version).startswith("v2") else "")
        raise ValueError(f"{what}: codebase_version={version!r} in {path}; crl reads LeRobot's {CODEBASE_VERSION} format{hint}")
    if not isinstance(info.get("features"), dict) or not info.get("fps"):
        raise ValueError(f"{what}: {path} has no features or fps")
    return info


def read_table(path: Path, columns: list[str] | None = None, what: str = "the dataset"):
    """A parquet file as a pyarrow table (only ``columns``); a file that does not read (truncated, corrupt, or
    without those columns) is an error naming it."""
    pa, pq = _pa()
    try:
        return pq.read_table(path, columns=columns, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as error:
        raise ValueError(f"{what}: {path} does not read as parquet{' with columns ' + str(columns) if columns else ''} "
                         f"(truncated or corrupt?): {error}") from None


def data_files(root: str | Path, what: str = "the dataset") -> list[Path]:
    """The data parquet files of ``root`` in order (chunk, then file)."""
    found = sorted(Path(root).glob("data/chunk-*/file-*.parquet"))
    if not found:
        raise FileNotFoundError(f"{what}: no data files in {root} (expected {DATA_PATH.format(chunk_index=0, file_index=0)}, ...)")
    return found


def read_tasks(root: str | Path, what: str = "the dataset") -> list[str]:
    """The task strings by ``task_index`` (``meta/tasks.parquet``: pandas' index column, or a ``task`` column)."""
    path = Path(root) / TASKS_PATH
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no {TASKS_PATH} in {root}")
    table = read_table(path, what=what)
    meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    index = [c for c in meta.get("index_columns", []) if isinstance(c, str)]
    name = index[0] if index else "task"
    if name not in table.column_names or "task_index" not in table.column_names:
        raise ValueError(f"{what}: {path} has columns {table.column_names}; expected task_index and the task strings")
    by_index = dict(zip(table.column("task_index").to_pylist(), table.column(name).to_pylist()))
    if sorted(by_index) != list(range(len(by_index))):
        raise ValueError(f"{what}: {path} numbers its tasks {sorted(by_index)}; expected 0..{len(by_index) - 1}")
    return [by_index[i] for i in range(len(by_index))]


def column_array(table, name: str, feature: Mapping) -> np.ndarray:
    """A numeric column as an array ``[N, *shape]`` (``[N]`` for shape ``[1]``)."""
    column = table.column(name).combine_chunks()
    if list(feature["shape"]) == [1]:
        return column.to_numpy(zero_copy_only=False)
    return np.asarray(column.flatten().to_numpy(zero_copy_only=False)).reshape(len(column), *feature["shape"])
