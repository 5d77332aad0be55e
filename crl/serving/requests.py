"""A request checked against the policy's inputs, as the observation crl's env would give.

Each refusal is a :class:`~crl.serving.protocol.RequestError` naming the field, the value and what
the policy expects; the frames are copied into fresh tensors in crl's env layout (uint8 ``(3, H, W)``
per camera, float32 state), so the policy sees what it would see in the process.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from crl import keys
from crl.serving.protocol import MODES, REQUEST_KEYS, REQUIRED_KEYS, RequestError

__all__ = ["Request", "parse_request"]


@dataclass
class Request:
    """One checked request: the observation as crl's env writes it (batch size ``[]``), and what to do with it."""

    observation: TensorDict
    reset: bool = False
    mode: str = "action"


def parse_request(message: dict, *, cameras: list[str], image_size: tuple[int, int], state_size: int,
                  proprio: list[str] | None = None) -> Request:
    """``message`` checked against the policy's inputs and turned into the TensorDict crl's env would give.

    Args:
        cameras: the image entries the policy reads; image_size: their (H, W).
        state_size: the size of ``("observation", "state")``; proprio: its entries, named in errors.

    Example:
        >>> request = parse_request({"images": {"base_camera": np.zeros((3, 64, 64), np.uint8)},
        ...                          "state": np.zeros(20, np.float32), "instruction": "pick"},
        ...                         cameras=["base_camera"], image_size=(64, 64), state_size=20)
        >>> request.observation["observation", "image", "base_camera"].shape
        torch.Size([3, 64, 64])
    """
    missing = [k for k in REQUIRED_KEYS if k not in message and not (k == "state" and state_size == 0)]
    if missing:
        raise RequestError(f"missing key(s) {missing}; a request needs {list(REQUIRED_KEYS)} (and optionally 'reset', 'mode')")
    unknown = sorted(str(k) for k in message if k not in REQUEST_KEYS)
    if unknown:
        raise RequestError(f"unknown key(s) {unknown}; a request has {list(REQUEST_KEYS)}")
    reset, mode = message.get("reset", False), message.get("mode", "action")
    if not isinstance(reset, bool):
        raise RequestError(f"reset: {reset!r}; expected true or false")
    if mode not in MODES:
        raise RequestError(f"mode: {mode!r}; expected one of {list(MODES)}")
    instruction = message["instruction"]
    if not isinstance(instruction, str):
        raise RequestError(f"instruction: got {type(instruction).__name__} {instruction!r:.60}; expected a str")
    observation = {"image": _images(message["images"], cameras, image_size)}
    if state_size:
        observation["state"] = _state(message["state"], state_size, proprio)
    td = TensorDict({keys.OBSERVATION_KEY: observation, keys.INSTRUCTION_KEY: instruction}, batch_size=[])
    return Request(td, reset=reset, mode=mode)


def _images(images, cameras: list[str], size: tuple[int, int]) -> dict[str, torch.Tensor]:
    if not isinstance(images, dict):
        raise RequestError(f"images: got {type(images).__name__}; expected a map {{camera: uint8 array}} with cameras {cameras}")
    unknown = sorted(str(c) for c in images if c not in cameras)
    if unknown:
        raise RequestError(f"images: unknown camera(s) {unknown}; the policy reads {cameras}")
    missing = [c for c in cameras if c not in images]
    if missing:
        raise RequestError(f"images: missing camera(s) {missing}; the policy reads {cameras}")
    height, width = size
    out = {}
    for camera in cameras:
        image = images[camera]
        where = f"images[{camera!r}]"
        if not isinstance(image, np.ndarray):
            raise RequestError(f"{where}: got {type(image).__name__}; expected a uint8 numpy array (msgpack-numpy) "
                               f"of shape (3, {height}, {width})")
        if image.dtype != np.uint8:
            raise RequestError(f"{where}: dtype {image.dtype}; expected uint8 (0-255 RGB)")
        # a copy in fresh memory: the frame's buffer is read-only and of arbitrary alignment
        if image.shape == (3, height, width):
            out[camera] = torch.tensor(image)
        elif image.shape == (height, width, 3):  # channels last (cameras, ManiSkill's sensor_data), as crl's env permutes it
            out[camera] = torch.tensor(image).permute(2, 0, 1).contiguous()
        else:
            raise RequestError(f"{where}: shape {tuple(image.shape)}; expected (3, {height}, {width}) (channels first, as crl's "
                               f"env gives) or ({height}, {width}, 3) (channels last)")
    return out


def _state(state, size: int, proprio: list[str] | None) -> torch.Tensor:
    entries = f" ({', '.join(proprio)})" if proprio else ""
    if isinstance(state, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in state):
        state = np.asarray(state, dtype=np.float32)
    if not isinstance(state, np.ndarray):
        raise RequestError(f"state: got {type(state).__name__}; expected a float32 array of {size} values{entries}")
    if state.dtype.kind not in "iuf":
        raise RequestError(f"state: dtype {state.dtype}; expected float32 (other integer or float types are converted)")
    if state.shape != (size,):
        raise RequestError(f"state: shape {tuple(state.shape)}; expected ({size},), the policy's {size} state values{entries}")
    value = torch.tensor(state, dtype=torch.float32)
    bad = (~torch.isfinite(value)).nonzero().flatten().tolist()
    if bad:
        raise RequestError(f"state: {len(bad)} non-finite value(s) (NaN or inf) at index {bad[:8]}; expected finite values")
    return value
