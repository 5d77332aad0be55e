"""A crl policy behind a websocket: one observation in, the next action out, re-planning per connection.

- :func:`policy_metadata`: what a client needs to know first (the action layout, cameras and image
  size, the state, the task defaults the checkpoint carries, the instructions it was trained on).
- :class:`PolicyServer`: the asyncio websocket server (``websockets``). Each connection gets the
  metadata, then its own :class:`~crl.serving.session.ClosedLoopSession`; the policy runs on one
  worker thread, so requests of all connections take turns on it and the event loop stays free for
  handshakes and keep-alive pings.
- :func:`run_task`: the task a run directory trained on, from its ``results.json``.
- :func:`start_server_process`: ``scripts/serve.py`` in a subprocess on a free port (benchmarks, tests).

Bad requests are answered with ``{"error": ...}`` and the connection goes on; only a wrong token
(close code 1008) and a frame over the websocket's own limit (1009) end a connection.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hmac
import json
import logging
import re
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Sequence

from websockets import ConnectionClosed
from websockets.asyncio.server import ServerConnection, serve

from crl.envs.tasks import get_suite, get_task
from crl.modules.policy import CompressorVLAPolicy, make_closed_loop_actor
from crl.run_spec import RunSpec, replan_interval_of
from crl.serving.protocol import PROTOCOL_VERSION, RequestError, pack, unpack
from crl.serving.requests import parse_request
from crl.serving.session import ClosedLoopSession

__all__ = ["PolicyServer", "policy_metadata", "request_bytes", "run_task", "task_instructions", "start_server_process", "DEFAULT_HOST",
           "DEFAULT_PORT"]

logger = logging.getLogger("crl.serving")

#: loopback only: another machine reaches the server only where ``host=`` says so
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: frames up to this multiple of ``max_message_bytes`` are read and answered with an error; larger ones
#: close the connection unread (code 1009), so a client cannot make the server buffer without bound
HARD_LIMIT_FACTOR = 4


def request_bytes(policy: CompressorVLAPolicy) -> int:
    """The size of one well-formed request's arrays: every camera's uint8 frame and the float32 state
    (12,368 bytes for one 64 px camera and a state of 20)."""
    config = policy.config
    return len(config.cameras) * 3 * config.vision.image_size ** 2 + 4 * config.proprio_dim


def run_task(policy_dir: str | Path) -> tuple[str | None, list[str]]:
    """The task (or suite) the run that saved ``policy_dir`` trained on and its instructions, read from
    the run directory's ``results.json`` (``runs/bc/<run>/last/policy`` -> ``runs/bc/<run>/results.json``);
    ``(None, [])`` where there is none (a run still training, a policy saved alone).

    Example:
        >>> run_task("runs/bc/PickCube-seed0/last/policy")
        ('PickCube', ['pick up the red cube and move it to the goal'])
    """
    results = Path(policy_dir).parent.parent / "results.json"
    try:
        report = json.loads(results.read_text())
        task = report["task"]
        get_suite(task)
    except (OSError, ValueError, KeyError, TypeError):  # no file, not JSON, no task, or a task crl no longer knows
        return None, []
    given = (report.get("config") or {}).get("env", {}).get("instruction")  # env.instruction: every episode's
    return task, [given] if given else task_instructions(task)


def task_instructions(task: str) -> list[str]:
    """The training phrasings of ``task``, or of every task of a suite."""
    return [text for name in get_suite(task) for text in get_task(name).instructions]


def policy_metadata(policy: CompressorVLAPolicy, *, replan_interval: int | None, task: str | None = None,
                    instructions: Sequence[str] = (), max_message_bytes: int | None = None) -> dict:
    """The first message of every connection.

    ``policy`` fields are what the checkpoint carries (``PolicyConfig.camera_views``, ``proprio``,
    ``replan_interval``; ``None``: the task's registered setting), so a client builds the env that
    :func:`crl.evaluation.evaluate` would; ``task_defaults`` is the task's :class:`~crl.run_spec.RunSpec`
    where the task is known.

    Example:
        >>> policy_metadata(policy, replan_interval=None)["action"]
        {'dim': 4, 'chunk_size': 8, 'dtype': 'float32', 'replan_interval': 8}
    """
    config = policy.config
    size = config.vision.image_size
    spec = None
    if task is not None:
        spec = RunSpec.resolve(task, replan_interval=replan_interval, chunk_size=config.chunk_size)
    entries = config.proprio if config.proprio is not None else (list(spec.proprio) if spec and spec.proprio else None)
    return {
        "type": "metadata",
        "protocol": PROTOCOL_VERSION,
        "action": {"dim": config.action_dim, "chunk_size": config.chunk_size, "dtype": "float32",
                   "replan_interval": replan_interval or config.chunk_size},  # steps of each chunk executed, then a new one
        "images": {"cameras": list(config.cameras), "height": size, "width": size, "channels": 3, "dtype": "uint8",
                   "layout": "CHW", "accepted_layouts": ["CHW", "HWC"]},
        "state": {"size": config.proprio_dim, "dtype": "float32", "entries": entries},
        "policy": {"camera_views": config.camera_views, "proprio": config.proprio, "replan_interval": config.replan_interval,
                   "compressor": config.compressor.variant, "visual_tokens": config.visual_tokens},
        "task": task,
        "instructions": list(instructions),
        "task_defaults": dataclasses.asdict(spec) if spec is not None else None,
        "limits": {"max_message_bytes": max_message_bytes},
    }


class PolicyServer:
    """Serves one policy over websockets to any number of clients, each with its own episode.

    Args:
        policy: the policy (put in eval mode).
        replan_interval: steps of each chunk executed before re-planning; ``None``: the checkpoint's
            (``policy.config.replan_interval``), else the task's (as ``scripts/rollout_eval.py`` resolves it),
            else the whole chunk.
        task, instructions: what the policy was trained on, for the metadata (:func:`run_task`);
            ``instructions=None``: the task's training phrasings (none where the task is unknown).
        token: a shared secret every client must present (``Authorization: Bearer <token>`` or a first
            message ``{"token": <token>}``); ``None``: none asked for.
        max_message_bytes: requests larger than this are answered with an error (default: twice a
            well-formed request, :func:`request_bytes`, plus 64 KiB).

    Example:
        >>> server = PolicyServer(CompressorVLAPolicy.from_pretrained("runs/bc/<run>/last/policy"))
        >>> server.run()  # ws://127.0.0.1:8765 until interrupted
        >>> with server.running(port=0) as port:  # or in a background thread, on a free port
        ...     client = Client("127.0.0.1", port)
    """

    def __init__(self, policy: CompressorVLAPolicy, *, replan_interval: int | None = None, task: str | None = None,
                 instructions: Sequence[str] | None = None, token: str | None = None, max_message_bytes: int | None = None,
                 auth_timeout_s: float = 10.0):
        if token is not None and (not isinstance(token, str) or not token):
            raise ValueError(f"token={token!r}; expected a non-empty string (or None for no token)")
        chunk = policy.config.chunk_size
        given = replan_interval if replan_interval is not None else policy.config.replan_interval
        self.replan_interval = replan_interval_of(get_suite(task), given, chunk) if task is not None else given
        self.policy = policy.eval()
        self.actor = make_closed_loop_actor(policy, self.replan_interval)  # checks the interval against the chunk
        if instructions is None:
            instructions = task_instructions(task) if task is not None else []
        self.max_message_bytes = max_message_bytes or 2 * request_bytes(policy) + 64 * 1024
        self.token = token
        self.auth_timeout_s = auth_timeout_s
        self.metadata = policy_metadata(policy, replan_interval=self.replan_interval, task=task, instructions=instructions,
                                        max_message_bytes=self.max_message_bytes)
        config = policy.config
        self._inputs = dict(cameras=list(config.cameras), image_size=(config.vision.image_size,) * 2,
                            state_size=config.proprio_dim, proprio=self.metadata["state"]["entries"])
        # one worker: the policy runs one request at a time, off the event loop
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="crl-policy")
        #: (host, port) the server listens on, once it does
        self.address: tuple[str, int] | None = None

    # -- one request ---------------------------------------------------------------------------

    def answer(self, session: ClosedLoopSession, frame: bytes | str) -> dict:
        """The reply to one received frame: the action (or chunk), or ``{"error": ...}``."""
        try:
            if len(frame) > self.max_message_bytes:
                raise RequestError(f"message of {len(frame)} bytes; expected at most max_message_bytes={self.max_message_bytes} "
                                   f"(one request of this policy is about {request_bytes(self.policy)} bytes)")
            request = parse_request(unpack(frame), **self._inputs)
            if request.mode == "chunk":
                return {"chunk": session.chunk(request.observation).numpy()}
            action, replanned = session.act(request.observation, reset=request.reset)
            return {"action": action.numpy(), "replanned": replanned}
        except RequestError as error:
            return {"error": str(error)}
        except Exception as error:  # a bug, not the client's fault: said so, and the server goes on
            logger.exception("internal error answering a request")
            return {"error": f"internal error ({type(error).__name__}: {error}); the request was well formed"}

    # -- connections ---------------------------------------------------------------------------

    async def _admit(self, connection: ServerConnection) -> bool:
        """Whether ``connection`` presented the token (always, where none is set); refused: an error, then close 1008."""
        if self.token is None:
            return True
        header = connection.request.headers.get("Authorization")
        given = None
        if header is not None:
            scheme, _, value = header.partition(" ")
            given = value.strip() if scheme.lower() == "bearer" else None
        else:
            try:
                first = unpack(await asyncio.wait_for(connection.recv(), self.auth_timeout_s))
                given = first.get("token")
            except (RequestError, TimeoutError):
                pass
            except ConnectionClosed:
                return False
        if isinstance(given, str) and hmac.compare_digest(given.encode(), self.token.encode()):
            return True
        logger.warning("refused %s: wrong or missing token", connection.remote_address)
        await connection.send(pack({"error": "token: wrong or missing shared secret; expected the server's token as "
                                             "'Authorization: Bearer <token>' or a first message {'token': <token>}"}))
        await connection.close(1008, "wrong or missing token")
        return False

    async def _handle(self, connection: ServerConnection) -> None:
        if not await self._admit(connection):
            return
        await connection.send(pack(self.metadata))
        session = ClosedLoopSession(self.actor)
        loop = asyncio.get_running_loop()
        requests = errors = 0
        try:
            async for frame in connection:
                reply = await loop.run_in_executor(self._worker, self.answer, session, frame)
                requests, errors = requests + 1, errors + ("error" in reply)
                await connection.send(pack(reply))
        except ConnectionClosed:
            pass
        logger.info("%s left after %d requests (%d refused)", connection.remote_address, requests, errors)

    # -- running -------------------------------------------------------------------------------

    async def serve(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, ready: Callable[[str, int], None] | None = None,
                    stop: asyncio.Event | None = None) -> None:
        """Listen on ``host:port`` (``port=0``: a free one) until ``stop`` is set (forever without one);
        ``ready(host, port)`` is called once it listens."""
        async with serve(self._handle, host, port, compression=None,  # frames are mostly pixels: deflate costs latency
                         max_size=HARD_LIMIT_FACTOR * self.max_message_bytes,
                         origins=[None]) as server:  # no browser: a web page cannot drive the robot through this port
            self.address = server.sockets[0].getsockname()[:2]
            if ready is not None:
                ready(*self.address)
            if stop is None:
                await server.serve_forever()
            else:
                await stop.wait()

    def run(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, ready: Callable[[str, int], None] | None = None) -> None:
        """:meth:`serve` in this thread until interrupted."""
        asyncio.run(self.serve(host, port, ready=ready))

    @contextmanager
    def running(self, host: str = DEFAULT_HOST, port: int = 0, *, timeout_s: float = 30.0) -> Iterator[int]:
        """The server on its own event loop in a background thread while the block runs; yields the port."""
        started, state = threading.Event(), {}

        async def main() -> None:
            loop, stop = asyncio.get_running_loop(), asyncio.Event()
            state["stop"] = lambda: loop.call_soon_threadsafe(stop.set)
            await self.serve(host, port, ready=lambda *_: started.set(), stop=stop)

        def thread_main() -> None:
            try:
                asyncio.run(main())
            except BaseException as error:  # handed to the caller's thread below
                state["error"] = error
                started.set()

        thread = threading.Thread(target=thread_main, name="crl-policy-server", daemon=True)
        thread.start()
        if not started.wait(timeout_s) or "error" in state:
            raise RuntimeError(f"the policy server did not start on {host}:{port}") from state.get("error")
        try:
            yield self.address[1]
        finally:
            state["stop"]()
            thread.join(timeout_s)


SERVE_SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "serve.py"


def start_server_process(checkpoint: str | Path, *overrides: str, env: dict | None = None,
                         timeout_s: float = 120.0) -> tuple[subprocess.Popen, int]:
    """``scripts/serve.py checkpoint=... port=0 <overrides>`` in a subprocess; returns it and its port once it
    listens. Its output is read on in a thread (``process.lines``), so a full pipe never blocks it; the
    caller ends it (``process.terminate()``).

    Example:
        >>> process, port = start_server_process("runs/bc/<run>", "threads=1")
        >>> client = Client("127.0.0.1", port)
    """
    process = subprocess.Popen([sys.executable, str(SERVE_SCRIPT), f"checkpoint={checkpoint}", "port=0", *overrides],
                               cwd=SERVE_SCRIPT.parents[1], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    process.lines = []
    timer = threading.Timer(timeout_s, process.kill)  # a server that never says where it listens
    timer.start()
    try:
        for line in process.stdout:
            process.lines.append(line)
            found = re.search(r"listening on ws://\S+:(\d+) ", line)
            if found:
                threading.Thread(target=lambda: process.lines.extend(process.stdout), daemon=True).start()
                return process, int(found.group(1))
    finally:
        timer.cancel()
    process.wait()
    raise RuntimeError(f"scripts/serve.py exited ({process.returncode}) before listening:\n" + "".join(process.lines)[-3000:])

