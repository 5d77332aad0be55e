"""One connection's episode: the actions of crl's own closed-loop actor, bit for bit, with re-plans and resets."""

import torch
from tensordict import TensorDict

from crl import keys
from crl.modules import make_closed_loop_actor
from crl.serving.requests import parse_request
from crl.serving.session import ClosedLoopSession

from .conftest import REPLAN, observation

#: 12 steps, a reset at step 7 (mid-chunk): chunks start at 0, 3, 6, then 7 and 10
STEPS = 12
RESETS = {0, 7}
REPLANNED = [True, False, False, True, False, False, True, True, False, False, True, False]
INPUTS = dict(cameras=["base_camera"], image_size=(64, 64), state_size=20)


def observation_td(seed: int) -> TensorDict:
    return parse_request(observation(seed), **INPUTS).observation


def in_process_actions(policy, seeds, resets=RESETS, replan=REPLAN) -> list[torch.Tensor]:
    """The closed-loop actor as a hand-written loop drives it: one tensordict, the observation replaced each step."""
    actor = make_closed_loop_actor(policy, replan)
    td, actions = None, []
    for t, seed in enumerate(seeds):
        fresh = observation_td(seed)
        if t in resets:
            td = fresh
        else:
            td.update(fresh)
        td.set("is_init", torch.tensor([t in resets]))
        with torch.no_grad():
            td = actor(td)
        actions.append(td[keys.ACTION_KEY].clone())
    return actions


def planned_actions(policy, seeds, resets=RESETS, replan=REPLAN) -> list[torch.Tensor]:
    """What the actor means: at each re-plan the policy's chunk for that step's observation, then its next actions."""
    actions, chunk, start = [], None, 0
    for t, seed in enumerate(seeds):
        if t in resets or t - start == replan:
            with torch.no_grad():
                chunk, start = policy(observation_td(seed))[keys.ACTION_CHUNK_KEY], t
        actions.append(chunk[t - start])
    return actions


class TestClosedLoopSession:
    def test_actions_are_the_closed_loop_actors_bit_for_bit(self, policy):
        seeds = range(100, 100 + STEPS)
        session = ClosedLoopSession(make_closed_loop_actor(policy, REPLAN))
        got = [session.act(observation_td(s), reset=t in RESETS) for t, s in enumerate(seeds)]
        expected, planned = in_process_actions(policy, seeds), planned_actions(policy, seeds)
        for t, ((action, _), ref, plan) in enumerate(zip(got, expected, planned)):
            assert action.numpy().tobytes() == ref.numpy().tobytes() == plan.numpy().tobytes(), f"step {t}"
        assert [replanned for _, replanned in got] == REPLANNED

    def test_the_first_request_starts_an_episode_without_reset(self, policy):
        session = ClosedLoopSession(make_closed_loop_actor(policy, REPLAN))
        action, replanned = session.act(observation_td(100))
        assert replanned and torch.equal(action, planned_actions(policy, [100])[0])

    def test_a_chunk_request_leaves_the_episode_as_it_was(self, policy):
        seeds = list(range(100, 105))
        session = ClosedLoopSession(make_closed_loop_actor(policy, REPLAN))
        got = []
        for t, seed in enumerate(seeds):
            chunk = session.chunk(observation_td(999))
            got.append(session.act(observation_td(seed), reset=t == 0)[0])
        with torch.no_grad():
            assert torch.equal(chunk, policy(observation_td(999))[keys.ACTION_CHUNK_KEY]) and chunk.shape == (8, 4)
        assert all(torch.equal(a, b) for a, b in zip(got, in_process_actions(policy, seeds, resets={0})))

    def test_whole_chunks_without_a_replan_interval(self, policy):
        seeds = range(100, 110)
        session = ClosedLoopSession(make_closed_loop_actor(policy, None))
        flags = [session.act(observation_td(s), reset=t == 0)[1] for t, s in enumerate(seeds)]
        assert flags == [True] + [False] * 7 + [True, False]
