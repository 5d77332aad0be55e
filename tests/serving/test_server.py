"""The policy server over a real websocket on loopback: metadata, actions, every bad request, tokens, binding."""

import re
import threading

import msgpack
import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosedError, InvalidStatus
from websockets.sync.client import connect

from crl import keys
from crl.serving import PROTOCOL_VERSION, Client, ServerError
from crl.serving.protocol import pack, unpack
from crl.serving.requests import parse_request
from crl.serving.server import PolicyServer

from .conftest import PICK, REPLAN, observation
from .test_session import REPLANNED, RESETS, STEPS, in_process_actions


def raw(port: int, **kwargs):
    """A bare websocket to the server, its metadata read."""
    connection = connect(f"ws://127.0.0.1:{port}", compression=None, proxy=None, max_size=None, **kwargs)
    unpack(connection.recv(timeout=30))
    return connection


def ask(connection, frame) -> dict:
    connection.send(frame)
    return unpack(connection.recv(timeout=30))


class TestMetadata:
    def test_sent_on_connect(self, server, policy):
        with Client("127.0.0.1", server.port) as client:
            meta = client.metadata
        assert meta["type"] == "metadata" and meta["protocol"] == PROTOCOL_VERSION
        assert meta["action"] == {"dim": 4, "chunk_size": 8, "dtype": "float32", "replan_interval": REPLAN}
        assert meta["images"] == {"cameras": ["base_camera"], "height": 64, "width": 64, "channels": 3, "dtype": "uint8",
                                  "layout": "CHW", "accepted_layouts": ["CHW", "HWC"]}
        assert meta["state"] == {"size": 20, "dtype": "float32", "entries": ["qpos", "is_grasped", "tcp_pose", "goal_pos"]}
        assert meta["policy"] == {"camera_views": None, "proprio": None, "replan_interval": None, "compressor": "stc_src",
                                  "visual_tokens": 32}
        assert meta["task"] == "PickCube" and meta["instructions"] == [PICK]
        assert meta["task_defaults"]["control_mode"] == "pd_ee_delta_pos" and meta["task_defaults"]["max_episode_steps"] == 100
        assert meta["limits"]["max_message_bytes"] == server.max_message_bytes == 2 * (3 * 64 * 64 + 4 * 20) + 64 * 1024

    def test_the_checkpoints_replan_interval_else_the_tasks(self, policy):
        policy.config.replan_interval = 2
        try:
            assert PolicyServer(policy).metadata["action"]["replan_interval"] == 2
            assert PolicyServer(policy, replan_interval=5).metadata["action"]["replan_interval"] == 5
        finally:
            policy.config.replan_interval = None
        assert PolicyServer(policy, task="TwoRobotStackCube").replan_interval == 4  # the task's TaskSpec.replan_interval
        assert PolicyServer(policy).metadata["action"]["replan_interval"] == 8  # none anywhere: the whole chunk
        with pytest.raises(ValueError, match=r"replan_interval=9 must be in \[1, model.chunk_size=8\]"):
            PolicyServer(policy, replan_interval=9, task="PickCube")


class TestActions:
    def test_bit_identical_to_the_in_process_closed_loop_actor(self, server, policy):
        seeds = range(100, 100 + STEPS)
        expected = in_process_actions(policy, seeds)
        with Client("127.0.0.1", server.port) as client:
            replies = [client.request({**observation(s), **({"reset": True} if t in RESETS else {})}) for t, s in enumerate(seeds)]
        for t, (reply, ref) in enumerate(zip(replies, expected)):
            assert reply["action"].dtype == np.float32 and reply["action"].shape == (4,)
            assert reply["action"].tobytes() == ref.numpy().tobytes(), f"step {t}"
        assert [r["replanned"] for r in replies] == REPLANNED

    def test_client_act_reset_and_channels_last(self, server, policy):
        seeds = list(range(100, 110))
        expected = in_process_actions(policy, seeds, resets={0, 4})
        with Client("127.0.0.1", server.port) as client:
            got = []
            for t, seed in enumerate(seeds):
                if t == 4:
                    client.reset()
                got.append(client.act(**observation(seed, channels_last=t % 2 == 1)))
        assert all(a.tobytes() == b.numpy().tobytes() for a, b in zip(got, expected))

    def test_chunk_mode(self, server, policy):
        message = observation(5)
        with Client("127.0.0.1", server.port) as client:
            chunk = client.chunk(**message)
        with torch.no_grad():
            reference = policy(parse_request(message, cameras=["base_camera"], image_size=(64, 64), state_size=20).observation)
        assert chunk.shape == (8, 4) and chunk.tobytes() == reference[keys.ACTION_CHUNK_KEY].numpy().tobytes()

    def test_concurrent_clients_keep_their_own_episodes(self, server, policy):
        runs = {k: list(range(200 + 50 * k, 200 + 50 * k + 9)) for k in range(3)}
        got, errors = {}, []

        def drive(k):
            try:
                with Client("127.0.0.1", server.port) as client:
                    got[k] = [client.act(**observation(s)) for s in runs[k]]
            except Exception as error:  # reported below, in the test's thread
                errors.append(error)

        threads = [threading.Thread(target=drive, args=(k,)) for k in runs]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(120)
        assert not errors
        for k, seeds in runs.items():
            assert all(a.tobytes() == b.numpy().tobytes() for a, b in zip(got[k], in_process_actions(policy, seeds, resets={0})))


_DROP = object()


def _with(**changes):
    """A good request (observation 1) with ``changes`` made (``_DROP``: the key removed), packed when called."""
    def make():
        message = observation(1)
        for key, value in changes.items():
            if value is _DROP:
                del message[key]
            else:
                message[key] = value
        return pack(message)
    return make


_image = observation(1)["images"]["base_camera"]
_state = observation(1)["state"]

#: (name, frame, what the error must say): every bad request names its field and what was expected
BAD_REQUESTS = [
    ("no images", _with(images=_DROP), r"missing key\(s\) \['images'\]; a request needs \['images', 'state', 'instruction'\]"),
    ("no state", _with(state=_DROP), r"missing key\(s\) \['state'\]"),
    ("no instruction", _with(instruction=_DROP), r"missing key\(s\) \['instruction'\]"),
    ("a typo", _with(rest=True), r"unknown key\(s\) \['rest'\]; a request has \['images', 'state', 'instruction', 'reset', 'mode'\]"),
    ("images a list", _with(images=[_image]), r"images: got list; expected a map \{camera: uint8 array\} with cameras \['base_camera'\]"),
    ("unknown camera", _with(images={"base_camera": _image, "hand_camera": _image}),
     r"images: unknown camera\(s\) \['hand_camera'\]; the policy reads \['base_camera'\]"),
    ("missing camera", _with(images={}), r"images: missing camera\(s\) \['base_camera'\]"),
    ("image too small", _with(images={"base_camera": _image[:, :32, :32].copy()}),
     r"images\['base_camera'\]: shape \(3, 32, 32\); expected \(3, 64, 64\) \(channels first, as crl's env gives\) or \(64, 64, 3\)"),
    ("image RGBA", _with(images={"base_camera": np.zeros((4, 64, 64), np.uint8)}), r"images\['base_camera'\]: shape \(4, 64, 64\)"),
    ("image float", _with(images={"base_camera": _image.astype(np.float32)}),
     r"images\['base_camera'\]: dtype float32; expected uint8"),
    ("image bytes", _with(images={"base_camera": _image.tobytes()}),
     r"images\['base_camera'\]: got bytes; expected a uint8 numpy array \(msgpack-numpy\) of shape \(3, 64, 64\)"),
    ("state NaN", _with(state=np.where(np.arange(20) == 3, np.nan, _state).astype(np.float32)),
     r"state: 1 non-finite value\(s\) \(NaN or inf\) at index \[3\]; expected finite values"),
    ("state inf", _with(state=np.full(20, np.inf, np.float32)), r"state: 20 non-finite value\(s\)"),
    ("state too short", _with(state=_state[:19].copy()),
     r"state: shape \(19,\); expected \(20,\), the policy's 20 state values \(qpos, is_grasped, tcp_pose, goal_pos\)"),
    ("state 2-D", _with(state=_state.reshape(1, 20)), r"state: shape \(1, 20\); expected \(20,\)"),
    ("state bool", _with(state=np.zeros(20, bool)), r"state: dtype bool; expected float32"),
    ("state a string", _with(state="0 0 0"), r"state: got str; expected a float32 array of 20 values"),
    ("state of strings", _with(state=np.array(["0"] * 20)), r"an array of dtype <U1 is refused"),
    ("instruction an int", _with(instruction=3), r"instruction: got int 3; expected a str"),
    ("instruction a list", _with(instruction=[PICK]), r"instruction: got list .*; expected a str"),
    ("reset a string", _with(reset="yes"), r"reset: 'yes'; expected true or false"),
    ("unknown mode", _with(mode="chunks"), r"mode: 'chunks'; expected one of \['action', 'chunk'\]"),
    ("not msgpack", lambda: b"\xc1\xc1\xc1", r"not a msgpack message \(FormatError\)"),
    ("a msgpack list", lambda: pack([1, 2]), r"got a msgpack list; expected a map"),
    ("a text frame", lambda: "hello", r"got a text frame; expected a binary frame"),
    ("an object array", lambda: msgpack.packb({"state": {b"nd": True, b"type": "|O", b"kind": b"O", b"shape": [1], b"data": b"x"}}),
     r"an array of dtype object \(pickled\) is refused"),
]


class TestBadRequests:
    @pytest.mark.parametrize("name, frame, expected", BAD_REQUESTS, ids=[b[0] for b in BAD_REQUESTS])
    def test_answered_with_an_error_and_the_episode_goes_on(self, server, policy, name, frame, expected):
        """A bad request in the middle of an episode: an error naming the field, then the episode goes on as if it had not come."""
        seeds = [100, 101, 102]
        reference = in_process_actions(policy, seeds, resets={0})
        connection = raw(server.port)
        try:
            first = ask(connection, pack({**observation(seeds[0]), "reset": True}))
            reply = ask(connection, frame())
            assert set(reply) == {"error"} and re.search(expected, reply["error"]), reply
            rest = [ask(connection, pack(observation(s))) for s in seeds[1:]]
        finally:
            connection.close()
        assert [r["action"].tobytes() for r in [first, *rest]] == [a.numpy().tobytes() for a in reference]

    def test_over_max_message_bytes_answered_the_connection_goes_on(self, server):
        with Client("127.0.0.1", server.port) as client:
            reply = client.request({**observation(0), "instruction": "x" * server.max_message_bytes})
            assert f"expected at most max_message_bytes={server.max_message_bytes}" in reply["error"]
            assert client.act(**observation(0)).shape == (4,)

    def test_over_the_websocket_limit_the_connection_closes_the_server_stays(self, server):
        connection = raw(server.port)
        connection.send(b"\x00" * (4 * server.max_message_bytes + 1))
        with pytest.raises(ConnectionClosedError) as closed:
            connection.recv(timeout=30)
        assert closed.value.rcvd.code == 1009  # message too big, unread
        with Client("127.0.0.1", server.port) as client:
            assert client.act(**observation(0)).shape == (4,)

    def test_a_client_error_is_raised_with_the_servers_message(self, server):
        with Client("127.0.0.1", server.port) as client:
            with pytest.raises(ServerError, match=r"instruction: got int 3; expected a str"):
                client.act(observation(0)["images"], observation(0)["state"], 3)
            assert client.act(**observation(0)).shape == (4,)


@pytest.fixture(scope="module")
def guarded(policy):
    server = PolicyServer(policy, token="s3cret", auth_timeout_s=5)
    with server.running() as port:
        server.port = port
        yield server


class TestToken:
    def test_the_right_token_in_the_header(self, guarded):
        with Client("127.0.0.1", guarded.port, token="s3cret") as client:
            assert client.metadata["protocol"] == PROTOCOL_VERSION and client.act(**observation(0)).shape == (4,)

    def test_the_client_raises_the_refusal(self, guarded):
        with pytest.raises(ServerError, match=r"token: wrong or missing shared secret; expected the server's token as "
                                              r"'Authorization: Bearer <token>' or a first message \{'token': <token>\}"):
            Client("127.0.0.1", guarded.port, token="wrong")

    @pytest.mark.parametrize("header", ["Bearer wrong", "Basic s3cret", None])
    def test_a_wrong_or_missing_token_is_refused_and_closed(self, guarded, header):
        connection = connect(f"ws://127.0.0.1:{guarded.port}", proxy=None,
                             additional_headers={"Authorization": header} if header else None)
        if header is None:  # no header: the first message must be {"token": ...}, not an observation
            connection.send(pack(observation(0)))
        assert "token: wrong or missing" in unpack(connection.recv(timeout=30))["error"]
        with pytest.raises(ConnectionClosedError) as closed:
            connection.recv(timeout=30)
        assert closed.value.rcvd.code == 1008

    def test_the_token_as_the_first_message(self, guarded):
        connection = connect(f"ws://127.0.0.1:{guarded.port}", proxy=None)
        try:
            connection.send(pack({"token": "s3cret"}))
            assert unpack(connection.recv(timeout=30))["type"] == "metadata"
            assert ask(connection, pack(observation(0)))["action"].shape == (4,)
        finally:
            connection.close()


class TestBinding:
    def test_loopback_by_default(self, server):
        assert server.address[0] == "127.0.0.1"

    def test_a_browser_page_is_refused(self, server):
        """Loopback is reachable from any web page the machine's browser opens: pages send an Origin, python clients do not."""
        with pytest.raises(InvalidStatus, match="403"):
            connect(f"ws://127.0.0.1:{server.port}", proxy=None, origin="http://example.com")
