"""A served policy as a TorchRL actor; remote_eval.py against rollout_eval.py on the real simulator (slow); a soak test (slow)."""

import json
import os
import subprocess
import sys
import threading

import pytest
import torch

from crl import keys
from crl.serving import Client
from crl.serving.remote import RemoteActor, latency_ms, remote_env_kwargs
from crl.serving.server import start_server_process

from .conftest import ROOT, observation, tiny_policy
from .test_session import RESETS, STEPS, in_process_actions, observation_td


class TestRemoteActor:
    def test_the_in_process_actors_actions_reset_where_is_init_says(self, server, policy):
        seeds = range(100, 100 + STEPS)
        with Client("127.0.0.1", server.port) as client:
            actor = RemoteActor(client)
            got = []
            for t, seed in enumerate(seeds):
                td = observation_td(seed)
                td.set("is_init", torch.tensor([t in RESETS]))
                got.append(actor(td)[keys.ACTION_KEY])
        assert all(torch.equal(a, b) for a, b in zip(got, in_process_actions(policy, seeds)))
        assert len(actor.latencies) == STEPS and actor.in_keys[-1] == "is_init"

    def test_one_env_only(self, server):
        with Client("127.0.0.1", server.port) as client:
            with pytest.raises(ValueError, match=r"RemoteActor drives one env \(batch size \[\]\); got batch size \(2,\)"):
                RemoteActor(client)(observation_td(0).expand(2).clone())


def test_env_kwargs_from_the_metadata(server):
    meta = server.metadata
    assert remote_env_kwargs(meta) == {"image_size": 64, "cameras": ["base_camera"]}  # views and proprio: the task's
    carried = {**meta, "policy": {**meta["policy"], "proprio": ["qpos"], "camera_views": {"base_camera": {"fov": 1.0}}}}
    assert remote_env_kwargs(carried, {"max_episode_steps": 5}) == {
        "image_size": 64, "cameras": ["base_camera"], "proprio": ["qpos"], "camera_views": {"base_camera": {"fov": 1.0}},
        "max_episode_steps": 5}


def test_latency_ms():
    summary = latency_ms([0.001 * i for i in range(1, 101)])
    assert summary == pytest.approx({"median": 50.5, "p99": 99.0, "mean": 50.5, "requests": 100})


def _run(script: str, *overrides: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *overrides], capture_output=True, text=True,
                          timeout=600, cwd=ROOT, env=env)


@pytest.mark.slow  # ~1 min: two script processes and the simulator
def test_remote_eval_equals_rollout_eval_episode_for_episode(tmp_path):
    """The same checkpoint and seeds through the server and in the process: the same success per episode, and the
    same actions step for step (a random-weights policy seldom succeeds, so the actions carry the proof)."""
    from crl.envs import make_env
    from crl.modules import make_closed_loop_actor, with_init_tracker

    policy = tiny_policy()
    policy.config.replan_interval = 3  # recorded by its run: both sides re-plan every 3 steps of 8
    checkpoint = policy.save_pretrained(tmp_path / "run" / "last" / "policy")
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}  # the same arithmetic in every process
    common = ["env=PickCube", "episodes=3", "seed=1000000", "env.max_episode_steps=20"]
    local = _run("rollout_eval.py", f"checkpoint={checkpoint}", *common, f"output={tmp_path / 'local.json'}", "videos=0",
                 "attention_steps=[]", env=env)
    assert local.returncode == 0, local.stderr[-3000:]
    process, port = start_server_process(checkpoint, f"threads={torch.get_num_threads()}", env=env)
    try:
        remote = _run("remote_eval.py", f"port={port}", *common, f"output={tmp_path / 'remote.json'}", env=env)
        assert remote.returncode == 0, remote.stderr[-3000:]
        with Client("127.0.0.1", port) as client:  # the first episode again, every action kept
            served_env = with_init_tracker(make_env("PickCube", ignore_terminations=True,
                                                    **remote_env_kwargs(client.metadata, {"max_episode_steps": 20})))
            served_env.set_seed(1000000)
            with torch.no_grad():
                served = served_env.rollout(20, RemoteActor(client), break_when_any_done=True)
            served_env.close()
    finally:
        process.terminate()
        process.wait(30)
    local, remote = (json.loads((tmp_path / f"{name}.json").read_text()) for name in ("local", "remote"))
    assert remote["seeds"] == local["seeds"] == [1000000, 1000001, 1000002]
    assert remote["success_per_episode"] == local["success_per_episode"] and remote["success_rate"] == local["success_rate"]
    assert remote["subgoal_rates"] == local["subgoal_rates"] and remote["mean_episode_length"] == local["mean_episode_length"] == 20
    assert remote["replan_interval"] == local["replan_interval"] == 3

    reference_env = with_init_tracker(make_env("PickCube", image_size=64, cameras=["base_camera"], ignore_terminations=True,
                                               max_episode_steps=20))
    reference_env.set_seed(1000000)
    with torch.no_grad():
        reference = reference_env.rollout(20, make_closed_loop_actor(policy.eval(), 3), break_when_any_done=True)
    reference_env.close()
    assert served[keys.ACTION_KEY].shape == (20, 4)
    assert torch.equal(served[keys.ACTION_KEY], reference[keys.ACTION_KEY])  # bit for bit
    assert torch.equal(served["next", *keys.STATE_KEY], reference["next", *keys.STATE_KEY])


@pytest.mark.slow  # ~20 s: 4 clients x 1,000 requests against scripts/serve.py
def test_soak_server_memory_stays_bounded(run_dir):
    """Four clients, reconnecting every 100 requests, one bad request in 20: the server's RSS grows < 50 MB after warm-up."""
    import psutil

    process, port = start_server_process(run_dir, "threads=1")
    frames = [observation(s) for s in range(8)]
    errors: list[Exception] = []

    def client_loop(requests: int) -> None:
        try:
            for start in range(0, requests, 100):
                with Client("127.0.0.1", port) as client:
                    for i in range(start, min(start + 100, requests)):
                        message = frames[i % len(frames)]
                        if i % 20 == 19:
                            assert "error" in client.request({**message, "state": message["state"][:3]})
                        else:
                            assert client.act(**message).shape == (4,)
        except Exception as error:  # raised in the test's thread below
            errors.append(error)

    def round_of(requests: int) -> None:
        threads = [threading.Thread(target=client_loop, args=(requests,)) for _ in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(600)
        assert not errors, errors[0]

    try:
        server = psutil.Process(process.pid)
        round_of(200)  # warm-up: allocator pools, first connections
        warm = server.memory_info().rss
        round_of(800)
        grown = server.memory_info().rss - warm
    finally:
        process.terminate()
        process.wait(30)
    print(f"server RSS grew {grown / 2**20:.1f} MB over 3,200 requests after warm-up")  # shown with pytest -s
    assert grown < 50 * 2**20, f"server RSS grew {grown / 2**20:.1f} MB over 3,200 requests after warm-up"
