"""The wire format: msgpack maps and msgpack-numpy arrays, data only (nothing unpickled or built from raw memory)."""

import pickle
from pathlib import Path

import msgpack
import msgpack_numpy
import numpy as np
import pytest

from crl.serving.protocol import RequestError, pack, unpack


class _Touch:
    """Unpickled, it would create ``path``: the proof that a request never runs code."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return Path.touch, (self.path,)


def object_array_frame(data: bytes, kind: bytes) -> bytes:
    """What msgpack-numpy sends for an object array (kind O: a pickle), or a forged plain one (raw pointers)."""
    return msgpack.packb({"state": {b"nd": True, b"type": "|O", b"kind": kind, b"shape": [1], b"data": data}}, use_bin_type=True)


class TestPackUnpack:
    def test_arrays_round_trip_bit_exact(self):
        image = np.random.default_rng(0).integers(0, 256, (3, 64, 64), dtype=np.uint8)
        state = np.random.default_rng(1).standard_normal(20).astype(np.float32)
        message = unpack(pack({"images": {"base_camera": image}, "state": state, "instruction": "pick", "reset": True}))
        assert message["images"]["base_camera"].dtype == np.uint8 and np.array_equal(message["images"]["base_camera"], image)
        assert message["state"].tobytes() == state.tobytes() and message["instruction"] == "pick" and message["reset"] is True

    def test_a_pickled_object_array_is_refused_unopened(self, tmp_path):
        frame = object_array_frame(pickle.dumps(np.array([_Touch(tmp_path / "ran")], dtype=object)), kind=b"O")
        with pytest.raises(RequestError, match=r"an array of dtype object \(pickled\) is refused; expected bool, integer or float"):
            unpack(frame)
        assert not (tmp_path / "ran").exists()
        msgpack.unpackb(frame, object_hook=msgpack_numpy.decode)  # msgpack-numpy's own decoder runs it
        assert (tmp_path / "ran").exists()

    def test_an_object_array_from_raw_memory_is_refused(self):
        with pytest.raises(RequestError, match=r"an array of dtype object is refused"):
            unpack(object_array_frame(b"\x00" * 8, kind=b""))

    def test_a_string_array_is_refused(self):
        with pytest.raises(RequestError, match=r"an array of dtype <U1 is refused"):
            unpack(pack({"state": np.array(["a"] * 20)}))

    @pytest.mark.parametrize("frame, expected", [
        (b"\xc1garbage", r"not a msgpack message \(FormatError\); expected one msgpack map"),
        (pack({"a": 1}) + b"\x00", r"not a msgpack message \(ExtraData"),
        (b"", r"not a msgpack message"),
        (pack([1, 2, 3]), r"got a msgpack list; expected a map with keys \['images', 'state', 'instruction'\]"),
        ("a text frame", r"got a text frame; expected a binary frame holding one msgpack map"),
    ])
    def test_what_is_not_one_msgpack_map_is_named(self, frame, expected):
        with pytest.raises(RequestError, match=expected):
            unpack(frame)
