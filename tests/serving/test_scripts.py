"""scripts/serve.py in its own process (a run directory in, loopback, a token from the environment), and its config's refusals."""

import os

import pytest
from hydra import compose, initialize_config_dir

from crl.serving import Client, ServerError
from crl.serving.server import start_server_process

from .conftest import PICK, ROOT, observation


def load_script(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def config(name: str, *overrides: str):
    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        return compose(name, overrides=list(overrides))


class TestServeScript:
    def test_a_run_directory_on_loopback_with_a_token_from_the_environment(self, run_dir):
        """~10 s: the process's start-up. The run's policy and task, bound to 127.0.0.1, CRL_SERVE_TOKEN asked of every client."""
        process, port = start_server_process(run_dir, "threads=1", env={**os.environ, "CRL_SERVE_TOKEN": "from-env"})
        try:
            output = "".join(process.lines)
            assert f"{run_dir} is a run directory: using its last policy" in output
            assert f"listening on ws://127.0.0.1:{port} (token required)" in output
            with pytest.raises(ServerError, match="token: wrong or missing"):
                Client("127.0.0.1", port, token="guess")
            with Client("127.0.0.1", port, token="from-env") as client:
                assert client.metadata["task"] == "PickCube" and client.metadata["instructions"] == [PICK]
                assert client.metadata["action"]["replan_interval"] == 8  # PickCube's: whole chunks
                assert client.act(**observation(0)).shape == (4,)
        finally:
            process.terminate()
            process.wait(30)
        assert "from-env" not in "".join(process.lines)  # the secret is never printed


class TestServeConfig:
    def test_loopback_and_no_token_by_default(self, monkeypatch):
        monkeypatch.delenv("CRL_SERVE_TOKEN", raising=False)
        cfg = config("serve", "checkpoint=x")
        assert (cfg.host, cfg.port, cfg.token) == ("127.0.0.1", 8765, None)

    @pytest.mark.parametrize("override, expected", [
        ("port=70000", r"port=70000; expected an integer in \[0, 65535\]"),
        ("host=''", r"host=''; expected an address to bind"),
        ("threads=0", r"threads=0; expected an integer >= 1"),
        ("max_message_bytes=0", r"max_message_bytes=0; expected an integer >= 1"),
    ])
    def test_bad_settings_refused_before_the_policy_loads(self, override, expected, tmp_path):
        with pytest.raises(ValueError, match=expected):
            load_script("serve").main(config("serve", f"checkpoint={tmp_path}/none", override))

    def test_a_directory_without_a_policy(self, tmp_path):
        with pytest.raises(FileNotFoundError, match=r"holds no policy: expected a policy directory"):
            load_script("serve").main(config("serve", f"checkpoint={tmp_path}"))


class TestRemoteEvalConfig:
    @pytest.mark.parametrize("override, expected", [
        ("env=ColorSuite", r"env=ColorSuite is a suite; remote_eval.py evaluates one task"),
        ("env.num_envs=2", r"env.num_envs=2; expected 1"),
        ("episodes=0", r"episodes=0 must be >= 1"),
    ])
    def test_refused_before_connecting(self, override, expected):
        with pytest.raises(ValueError, match=expected):
            load_script("remote_eval").main(config("remote_eval", "port=1", override))
