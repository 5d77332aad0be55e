"""A crl policy over a websocket: ``scripts/serve.py`` serves it, :class:`Client` drives it (``docs/serving.md``).

- :mod:`crl.serving.protocol`: the wire format (msgpack maps, msgpack-numpy arrays) and its version;
- :mod:`crl.serving.requests`: a request checked against the policy's inputs;
- :mod:`crl.serving.session`: one connection's episode, through crl's own closed-loop actor;
- :mod:`crl.serving.server`: :class:`PolicyServer` and the metadata every connection gets first;
- :mod:`crl.serving.client`: :class:`Client`, synchronous;
- :mod:`crl.serving.remote`: :class:`RemoteActor` (a served policy as a TorchRL actor) and :func:`remote_evaluate`.

The client and the protocol need numpy, msgpack and websockets only; the server side (torch, the policy,
the envs) is imported on first use, so ``from crl.serving import Client`` stays light on a robot's computer.
"""

from importlib import import_module

from crl.serving.client import Client, ServerError
from crl.serving.protocol import PROTOCOL_VERSION, RequestError

__all__ = ["Client", "ServerError", "PROTOCOL_VERSION", "RequestError", "PolicyServer", "policy_metadata", "run_task",
           "ClosedLoopSession", "RemoteActor", "remote_evaluate"]

_SERVER_SIDE = {"PolicyServer": "server", "policy_metadata": "server", "run_task": "server", "ClosedLoopSession": "session",
                "RemoteActor": "remote", "remote_evaluate": "remote"}


def __getattr__(name: str):
    if name in _SERVER_SIDE:
        return getattr(import_module(f"crl.serving.{_SERVER_SIDE[name]}"), name)
    raise AttributeError(f"module 'crl.serving' has no attribute {name!r}")
