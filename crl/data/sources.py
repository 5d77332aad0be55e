"""The dataset formats ``data.source`` reads from a directory (``data.path``): one entry each.

A run whose ``data.source`` is a key of :data:`DATASET_SOURCES` trains on the rows of the dataset in
``data.path`` instead of generating demos; :mod:`crl.pipeline` asks the entry for each step, so a new
format is one :class:`DatasetSource` here (and its reader module):

- ``features(given)``: the ``data.<source>`` mapping of the dataset's features onto crl's;
- ``summary(path, features)``: what the run's spec takes from it cheaply (``episodes``, ``frame_stride``);
- ``check(path, features, needs, recorded_as)``: everything the run reads, checked before training;
- ``load(path, features, **kwargs)``: the training rows, as :func:`~crl.data.dataset.load_demo_dataset` makes a cache's.

Example:
    >>> lerobot = DATASET_SOURCES["lerobot"]
    >>> lerobot.summary(Path("tests/fixtures/lerobot/pickcube-smoke"), lerobot.features(None))["episodes"]
    4
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

__all__ = ["DatasetSource", "DATASET_SOURCES"]


@dataclass(frozen=True)
class DatasetSource:
    """One dataset format (see the module docstring); ``holds`` says what ``data.path`` must name, for errors."""

    holds: str
    features: Callable[[Mapping | None], object]
    summary: Callable[[Path, object], dict]
    check: Callable[[Path, object, dict, dict], dict]
    load: Callable[..., object]


def _lerobot_features(given):
    from crl.data.lerobot import LeRobotFeatures

    return LeRobotFeatures.from_config(given)


def _lerobot_summary(path, features):
    from crl.data.lerobot import lerobot_summary

    return lerobot_summary(path)


def _lerobot_check(path, features, needs, recorded_as):
    from crl.data.lerobot import check_lerobot_dataset

    return check_lerobot_dataset(path, features=features, **needs, recorded_as=recorded_as)


def _lerobot_load(path, features, **kwargs):
    from crl.data.lerobot import load_lerobot_dataset

    return load_lerobot_dataset(path, features=features, **kwargs)


def _rlds_features(given):
    from crl.data.rlds import RLDSFeatures

    return RLDSFeatures.from_config(given)


def _rlds_summary(path, features):
    from crl.data.rlds import rlds_summary

    return rlds_summary(path, split=features.split)


def _rlds_check(path, features, needs, recorded_as):  # an RLDS dataset records no crl settings: the checks on its files alone
    from crl.data.rlds import check_rlds_dataset

    return check_rlds_dataset(path, features=features, **needs)


def _rlds_load(path, features, **kwargs):
    from crl.data.rlds import load_rlds_dataset

    return load_rlds_dataset(path, features=features, **kwargs)


#: ``data.source`` -> its format (the keys are :data:`crl.data.dataset.READ_SOURCES`)
DATASET_SOURCES: dict[str, DatasetSource] = {
    "lerobot": DatasetSource("a LeRobot dataset directory (meta/info.json, data/chunk-000/file-000.parquet, ...)",
                             _lerobot_features, _lerobot_summary, _lerobot_check, _lerobot_load),
    "rlds": DatasetSource("an RLDS dataset's TFDS version directory (dataset_info.json, features.json, <name>-train.tfrecord-*)",
                          _rlds_features, _rlds_summary, _rlds_check, _rlds_load),
}
