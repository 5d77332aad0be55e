"""The policy server's wire format: msgpack maps, numpy arrays as msgpack-numpy encodes them.

Every message is one binary websocket frame holding one msgpack map. The server speaks first
(the metadata, :func:`crl.serving.server.policy_metadata`); then each request is one observation::

    {"images": {camera: uint8 (3, H, W)},   # channels first, as crl's env gives; (H, W, 3) is accepted too
     "state": float32 (S,),                 # the policy's proprio entries, in the metadata's order
     "instruction": str,
     "reset": bool,                         # optional: this observation starts a new episode
     "mode": "action" | "chunk"}            # optional: the next action (default) or a whole fresh chunk

and each reply is ``{"action": float32 (A,), "replanned": bool}``, ``{"chunk": float32 (chunk, A)}``
or ``{"error": str}`` naming the field and what was expected (:mod:`crl.serving.requests` checks them).

:func:`unpack` refuses the arrays msgpack-numpy would unpickle (dtype object) or build from raw
memory as Python objects: a request is data, never code. This module needs numpy and msgpack only,
so a client imports no torch.
"""

from __future__ import annotations

import msgpack
import msgpack_numpy
import numpy as np

__all__ = ["PROTOCOL_VERSION", "MODES", "REQUIRED_KEYS", "REQUEST_KEYS", "RequestError", "pack", "unpack"]

#: bumped whenever a message changes shape; a client refuses a server of another version
PROTOCOL_VERSION = 1
#: "action": the next action of the chunk being executed (the server re-plans); "chunk": a fresh whole chunk
MODES = ("action", "chunk")
REQUIRED_KEYS = ("images", "state", "instruction")
REQUEST_KEYS = (*REQUIRED_KEYS, "reset", "mode")
#: numpy dtype kinds an array in a request may have: bool, signed and unsigned integers, floats
_ARRAY_KINDS = "biuf"


class RequestError(ValueError):
    """A request the server cannot answer; the message names the field and what was expected."""


def pack(message: dict) -> bytes:
    """``message`` (numpy arrays anywhere in it) as one msgpack frame.

    Example:
        >>> unpack(pack({"state": np.zeros(3, np.float32)}))["state"]
        array([0., 0., 0.], dtype=float32)
    """
    return msgpack.packb(message, default=msgpack_numpy.encode, use_bin_type=True)


def _decode_array(obj: dict):
    """msgpack-numpy's array and scalar maps, only for plain numeric dtypes.

    msgpack-numpy unpickles ``kind == "O"`` arrays and builds ``np.ndarray(buffer=...)`` for any dtype
    it is told, an object dtype included (raw bytes read as Python object pointers); both are refused here.
    """
    if b"nd" not in obj:
        return obj
    kind = obj.get(b"kind", b"")
    descr = obj.get(b"type")
    try:
        dtype = np.dtype(descr.decode() if isinstance(descr, bytes) else descr) if kind == b"" else None
    except TypeError:
        dtype = None
    if dtype is None or dtype.kind not in _ARRAY_KINDS:
        shown = {b"O": "object (pickled)", b"V": "structured"}.get(kind, str(dtype if dtype is not None else descr))
        raise RequestError(f"an array of dtype {shown} is refused; expected bool, integer or float arrays (msgpack-numpy)")
    return msgpack_numpy.decode(obj)


def unpack(frame) -> dict:
    """One received frame as a dict; anything else is a :class:`RequestError` saying what arrived."""
    if isinstance(frame, str):
        raise RequestError("got a text frame; expected a binary frame holding one msgpack map (msgpack-numpy arrays)")
    try:
        message = msgpack.unpackb(frame, object_hook=_decode_array, raw=False)
    except RequestError:
        raise
    except Exception as error:  # msgpack's ExtraData, FormatError, StackError, ValueError ... or numpy's buffer errors
        said = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
        raise RequestError(f"not a msgpack message ({said}); expected one msgpack map "
                           "with numpy arrays as msgpack-numpy encodes them") from None
    if not isinstance(message, dict):
        raise RequestError(f"got a msgpack {type(message).__name__}; expected a map with keys {list(REQUIRED_KEYS)} "
                           f"(and optionally 'reset', 'mode')")
    return message
