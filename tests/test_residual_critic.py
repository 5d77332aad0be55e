"""benchmarks/residual_critic.py on a saved agent and replay: the critics' values by buffer and their action gradient."""

import json

import torch
from tensordict import TensorDict

from crl import keys
from crl.finetune import ResidualAgent, ResidualConfig
from crl.finetune.agent import BASE_DIR, OBSERVATION_KEY
from crl.finetune.run import ResidualReplay
from tests.conftest import load_benchmark


def rows(n: int, terminal_every: int) -> TensorDict:
    terminal = (torch.arange(n) % terminal_every == 0).unsqueeze(-1)
    return TensorDict({OBSERVATION_KEY: torch.randn(n, 6), keys.ACTION_KEY: torch.rand(n, 2) * 2 - 1,
                       ("next", *OBSERVATION_KEY): torch.randn(n, 6), ("next", keys.REWARD_KEY): -torch.ones(n, 1),
                       ("next", keys.DONE_KEY): terminal, ("next", keys.TERMINATED_KEY): terminal}, [n])


def saved_run(tmp_path, agent: ResidualAgent):
    last = tmp_path / "run" / "last"
    agent.save_pretrained(last / "policy")
    replay = ResidualReplay(capacity=100, batch_size=8)
    replay.online.extend(rows(40, 10))
    replay.demos.extend(rows(12, 4))
    replay.dumps(last / "replay")
    return tmp_path / "run"


def test_reads_a_runs_checkpoint_and_reports_each_buffer(tmp_path):
    torch.manual_seed(0)
    agent = ResidualAgent(ResidualConfig(observation_dim=6, action_dim=2, hidden=16))
    run = saved_run(tmp_path, agent)
    assert not (run / "last" / "policy" / BASE_DIR).exists()  # no frozen policy named: nothing copied (not the working directory)
    out = tmp_path / "critic.json"
    result = load_benchmark("residual_critic").main(["--run", str(run), "--output", str(out)])
    assert json.loads(out.read_text()) == result
    assert result["online"]["rows"] == 40 and result["online"]["success_rows"] == 4 and result["demos"]["success_rows"] == 3
    # a fresh actor's residual is 0: the value at its residual is the value at 0; a random critic moves with the action
    assert result["online"]["q_actor_residual"] == result["online"]["q_zero_residual"]
    assert result["online"]["actor_residual_abs"] == 0 and result["online"]["dq_da_abs"] > 0


def test_the_value_is_the_critics_minimum_not_the_targets(tmp_path):
    """Critics made constant (last layer 0, biases -1 and -2) after the targets were copied: every value is -2 (their
    minimum; their mean would be -1.5, the targets' anything else) and does not move with the action."""
    torch.manual_seed(0)
    agent = ResidualAgent(ResidualConfig(observation_dim=6, action_dim=2, hidden=16))
    params = agent.loss.qvalue_network_params
    with torch.no_grad():
        params["module", "net", "6", "weight"].zero_()
        params["module", "net", "6", "bias"].copy_(torch.tensor([[-1.0], [-2.0]]))
    result = load_benchmark("residual_critic").main(["--run", str(saved_run(tmp_path, agent)), "--output", str(tmp_path / "c.json")])
    for name in ("online", "demos"):
        assert result[name]["q"] == result[name]["q_perturbed"] == result[name]["q_success_rows"] == -2.0
        assert result[name]["dq_da_abs"] == 0 and result[name]["q_change_perturbed_abs"] == 0
    assert result["q_demo_minus_online"] == 0
