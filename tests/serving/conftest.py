"""A tiny random-weights policy (configs model=cpu, sized for PickCube) and a server of it on a free loopback port."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from crl.modules.factory import load_config_group, policy_from_config
from crl.serving.server import PolicyServer

ROOT = Path(__file__).resolve().parents[2]
PICK = "pick up the red cube and move it to the goal"
REPLAN = 3  # of chunks of 8: re-plans at steps 0, 3, 6, ... of an episode


def tiny_policy():
    torch.manual_seed(0)
    return policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4,
                              proprio_dim=20).eval()


@pytest.fixture(scope="session")
def policy():
    return tiny_policy()


@pytest.fixture(scope="session")
def run_dir(policy, tmp_path_factory):
    """The policy as scripts/bc.py leaves a run: ``last/policy`` and a ``results.json`` naming the task."""
    run = tmp_path_factory.mktemp("run")
    policy.save_pretrained(run / "last" / "policy")
    (run / "results.json").write_text(json.dumps({"task": "PickCube", "config": {"env": {"id": "PickCube", "instruction": None}}}))
    return run


@pytest.fixture(scope="module")
def server(policy):
    """The policy served with re-plans every 3 steps, in a background thread of this process."""
    server = PolicyServer(policy, replan_interval=REPLAN, task="PickCube")
    with server.running() as port:
        server.port = port
        yield server


def observation(seed: int, *, channels_last: bool = False) -> dict:
    """One random observation in the request layout (numpy): images, state, instruction; ``channels_last``:
    the same frame as (H, W, 3)."""
    g = np.random.default_rng(seed)
    image = g.integers(0, 256, (3, 64, 64), dtype=np.uint8)
    if channels_last:
        image = np.ascontiguousarray(image.transpose(1, 2, 0))
    return {"images": {"base_camera": image}, "state": g.standard_normal(20).astype(np.float32), "instruction": PICK}
