"""A request checked against the policy's inputs and turned into crl's env layout (the refusals: test_server.py, over the wire)."""

import numpy as np
import pytest
import torch

from crl import keys
from crl.serving.protocol import RequestError
from crl.serving.requests import parse_request

from .conftest import observation

INPUTS = dict(cameras=["base_camera"], image_size=(64, 64), state_size=20, proprio=["qpos", "tcp_pose"])


class TestParseRequest:
    def test_the_env_layout(self):
        message = observation(0)
        request = parse_request(message, **INPUTS)
        td = request.observation
        assert td.batch_size == () and (request.reset, request.mode) == (False, "action")
        image = td[(*keys.IMAGE_KEY, "base_camera")]
        assert image.dtype == torch.uint8 and image.shape == (3, 64, 64) and np.array_equal(image.numpy(), message["images"]["base_camera"])
        assert td[keys.STATE_KEY].dtype == torch.float32 and td[keys.STATE_KEY].numpy().tobytes() == message["state"].tobytes()
        assert td[keys.INSTRUCTION_KEY] == message["instruction"]

    def test_channels_last_is_the_same_observation(self):
        first, last = observation(0), observation(0, channels_last=True)
        assert last["images"]["base_camera"].shape == (64, 64, 3)
        a, b = (parse_request(m, **INPUTS).observation for m in (first, last))
        assert torch.equal(a[(*keys.IMAGE_KEY, "base_camera")], b[(*keys.IMAGE_KEY, "base_camera")])

    def test_a_state_of_another_real_type_or_a_list_is_converted(self):
        message = observation(0)
        expected = torch.tensor(message["state"])
        for state in (message["state"].astype(np.float64), message["state"].tolist()):
            td = parse_request({**message, "state": state}, **INPUTS).observation
            assert torch.equal(td[keys.STATE_KEY], expected)

    def test_a_float64_state_too_large_for_float32_is_refused(self):
        with pytest.raises(RequestError, match=r"state: 1 non-finite value\(s\) \(NaN or inf\) at index \[4\]"):
            parse_request({**observation(0), "state": np.where(np.arange(20) == 4, 1e300, 0.0)}, **INPUTS)

    def test_a_policy_without_proprio_needs_no_state(self):
        message = observation(0)
        del message["state"]
        td = parse_request(message, **{**INPUTS, "state_size": 0}).observation
        assert keys.STATE_KEY not in td.keys(True)

    def test_reset_and_chunk_mode(self):
        request = parse_request({**observation(0), "reset": True, "mode": "chunk"}, **INPUTS)
        assert (request.reset, request.mode) == (True, "chunk")
