"""Serve a saved policy over a websocket: one observation in, the next action out (docs/serving.md).

    python scripts/serve.py checkpoint=runs/bc/<run>                  # ws://127.0.0.1:8765
    CRL_SERVE_TOKEN=<secret> python scripts/serve.py checkpoint=DIR host=0.0.0.0 port=9000

On connect a client gets the metadata (action layout, cameras and image size, state entries, the task
and its instructions where known); then each request is one observation, each reply the next action,
the server keeping every connection's chunk and re-planning as crl's closed-loop actor does. Clients:
``crl.serving.Client``, ``scripts/remote_eval.py``.
"""

import hydra
import torch
from omegaconf import DictConfig

from crl.modules import CompressorVLAPolicy
from crl.pipeline import resolve_policy_dir
from crl.serving.server import PolicyServer, run_task


def check(cfg: DictConfig) -> None:
    """The settings that need no policy, checked before one is loaded."""
    if not isinstance(cfg.host, str) or not cfg.host:
        raise ValueError(f"host={cfg.host!r}; expected an address to bind, e.g. 127.0.0.1 (loopback) or 0.0.0.0 (every interface)")
    if not isinstance(cfg.port, int) or not 0 <= cfg.port <= 65535:
        raise ValueError(f"port={cfg.port!r}; expected an integer in [0, 65535] (0: a free port)")
    if cfg.token is not None and (not isinstance(cfg.token, str) or not cfg.token):
        raise ValueError("token: expected a non-empty string (or null for no token)")
    if cfg.threads is not None and (not isinstance(cfg.threads, int) or cfg.threads < 1):
        raise ValueError(f"threads={cfg.threads!r}; expected an integer >= 1, or null for torch's default")
    if cfg.max_message_bytes is not None and (not isinstance(cfg.max_message_bytes, int) or cfg.max_message_bytes < 1):
        raise ValueError(f"max_message_bytes={cfg.max_message_bytes!r}; expected an integer >= 1, or null")


@hydra.main(config_path="../configs", config_name="serve", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check(cfg)
    checkpoint = resolve_policy_dir(hydra.utils.to_absolute_path(cfg.checkpoint))
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    task, instructions = (cfg.task, None) if cfg.task is not None else run_task(checkpoint)
    server = PolicyServer(CompressorVLAPolicy.from_pretrained(checkpoint), replan_interval=cfg.replan_interval, task=task,
                          instructions=instructions, token=cfg.token, max_message_bytes=cfg.max_message_bytes)
    meta = server.metadata
    print(f"[serve] {checkpoint}: task {task or 'unknown'}, {meta['action']['dim']}-D actions in chunks of "
          f"{meta['action']['chunk_size']}, re-planning every {meta['action']['replan_interval']}; cameras "
          f"{meta['images']['cameras']} at {meta['images']['height']}x{meta['images']['width']}; state of {meta['state']['size']}")
    if cfg.token is None and cfg.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"[serve] warning: host={cfg.host} without a token: whoever reaches this port drives the policy "
              "(set CRL_SERVE_TOKEN)", flush=True)

    def ready(host: str, port: int) -> None:
        print(f"[serve] listening on ws://{host}:{port} ({'token required' if cfg.token else 'no token'})", flush=True)

    try:
        server.run(cfg.host, cfg.port, ready=ready)
    except KeyboardInterrupt:
        print("[serve] stopped")


if __name__ == "__main__":
    main()
