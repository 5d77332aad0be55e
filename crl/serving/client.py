"""A synchronous client of ``scripts/serve.py``: one connection, one episode at a time.

Example:
    >>> with Client("127.0.0.1", 8765) as client:
    ...     print(client.metadata["action"])          # {'dim': 4, 'chunk_size': 8, 'replan_interval': 8, ...}
    ...     client.reset()                            # the next observation starts an episode
    ...     action = client.act({"base_camera": frame}, state, "pick up the red cube and move it to the goal")
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from websockets.sync.client import connect

from crl.serving.protocol import PROTOCOL_VERSION, pack, unpack

__all__ = ["Client", "ServerError"]


class ServerError(RuntimeError):
    """The server refused a request (or the connection); the message is the server's, naming the field."""


class Client:
    """Connects to a policy server and receives its metadata (:attr:`metadata`).

    Args:
        host, port: where ``scripts/serve.py`` listens.
        token: the server's shared secret, sent as ``Authorization: Bearer <token>``; a wrong one is
            a :class:`ServerError` here.
        timeout_s: how long to wait for the connection and for each reply.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, token: str | None = None, *, timeout_s: float = 60.0):
        self.timeout_s = timeout_s
        headers = {"Authorization": f"Bearer {token}"} if token is not None else None
        # proxy=None: never through an HTTP proxy from the environment; compression=None: raw frames are faster
        self._connection = connect(f"ws://{host}:{port}", additional_headers=headers, compression=None, proxy=None,
                                   open_timeout=timeout_s, max_size=None)
        self._reset_next = False
        try:
            self.metadata: dict = self._receive()
        except Exception:
            self.close()
            raise
        if self.metadata.get("protocol") != PROTOCOL_VERSION:
            self.close()
            raise ServerError(f"the server speaks protocol {self.metadata.get('protocol')!r}; this client speaks {PROTOCOL_VERSION}")

    def request(self, message: Mapping[str, Any]) -> dict:
        """Send one request as it is and return the reply, an ``{"error": ...}`` reply included."""
        self._connection.send(pack(dict(message)))
        return unpack(self._connection.recv(timeout=self.timeout_s))

    def act(self, images: Mapping[str, Any], state: Any, instruction: str, *, reset: bool = False) -> np.ndarray:
        """The next action (float32, ``(action_dim,)``) for this observation; the server re-plans as
        :func:`crl.modules.make_closed_loop_actor` does. ``reset=True`` (or :meth:`reset` before)
        starts a new episode with it.

        ``images``: ``{camera: uint8 (3, H, W) or (H, W, 3)}``; ``state``: the policy's state vector.
        """
        reply = self._checked(self.request(self._observation(images, state, instruction, reset=reset or self._reset_next)))
        self._reset_next = False
        return reply["action"]

    def chunk(self, images: Mapping[str, Any], state: Any, instruction: str) -> np.ndarray:
        """A fresh chunk (float32, ``(chunk_size, action_dim)``) for this observation; the episode's
        step-by-step state on the server is left as it was."""
        return self._checked(self.request({**self._observation(images, state, instruction), "mode": "chunk"}))["chunk"]

    def reset(self) -> None:
        """Start a new episode at the next :meth:`act` (the rest of the current chunk is dropped)."""
        self._reset_next = True

    def close(self) -> None:
        self._connection.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @staticmethod
    def _observation(images, state, instruction, *, reset: bool = False) -> dict:
        message = {"images": {camera: np.asarray(image) for camera, image in images.items()}, "instruction": instruction}
        if state is not None:
            message["state"] = np.asarray(state)
        if reset:
            message["reset"] = True
        return message

    def _receive(self) -> dict:
        return self._checked(unpack(self._connection.recv(timeout=self.timeout_s)))

    @staticmethod
    def _checked(reply: dict) -> dict:
        if "error" in reply:
            raise ServerError(reply["error"])
        return reply
