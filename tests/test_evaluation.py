"""Closed-loop evaluation on the real simulator: determinism and seed bookkeeping."""

import pytest
import torch

from crl.evaluation import evaluate, policy_env_kwargs
from crl.modules.factory import load_config_group, policy_from_config


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4, proprio_dim=20)


class TestEvaluate:
    @pytest.mark.slow  # 37 s: the same episodes twice, once rendering the human view
    def test_same_policy_and_seed_same_episodes_with_or_without_the_human_view(self, policy):
        runs = [evaluate(policy, "PickCube", episodes=1, seed=1000007, record=1, progress=False, human_view=human,
                         env_kwargs=dict(max_episode_steps=12)) for human in (True, False)]
        assert runs[0]["seeds"] == runs[1]["seeds"] == [1000007]
        watched, unwatched = runs[0]["recordings"][0], runs[1]["recordings"][0]
        # rendering the human view (goal marker shown) leaves the policy's frames as they were
        assert torch.equal(watched.cameras["base_camera"], unwatched.cameras["base_camera"])
        assert watched.cameras["base_camera"].shape == (13, 3, 64, 64) and len(watched) == 13 and watched.seed == 1000007
        assert watched.human.shape == (13, 256, 256, 3) and watched.human.dtype == torch.uint8 and unwatched.human is None
        assert watched.human.float().std() > 10 and not torch.equal(watched.human[0], watched.human[-1])  # the arm moved
        assert len(watched.flags) == 13 and watched.flags[0] == {} and "is_grasped" in watched.flags[1]
        for name in watched.flags[-1]:  # a subgoal once reached stays reached
            reached = [f[name] for f in watched.flags[1:]]
            assert reached == sorted(reached)
        assert watched.flags[-1] == runs[0]["flags_per_episode"][0]
        assert runs[0]["policy_latency_ms"] > 0

    def test_demo_seeds_are_refused(self, policy):
        with pytest.raises(ValueError, match=r"evaluation seeds \[3\]"):
            evaluate(policy, "PickCube", episodes=2, seed=2, exclude_seeds=[0, 1, 3], progress=False)

    def test_an_env_and_several_processes_are_refused(self, policy):
        with pytest.raises(ValueError, match="evaluate got an env and num_envs=2"):
            evaluate(policy, "PickCube", episodes=2, env=object(), num_envs=2, progress=False)

    @pytest.mark.slow  # 66 s: one process against two spawned ones
    def test_several_processes_give_the_single_process_results(self, policy):
        kwargs = dict(episodes=3, seed=1000010, record=3, human_view=False, progress=False, env_kwargs=dict(max_episode_steps=6))
        single = evaluate(policy, "PickCube", **kwargs)
        multi = evaluate(policy, "PickCube", num_envs=2, **kwargs)
        assert multi["seeds"] == single["seeds"] == [1000010, 1000011, 1000012]
        assert multi["success_per_episode"] == single["success_per_episode"]
        assert multi["mean_episode_length"] == single["mean_episode_length"]
        assert multi["flags_per_episode"] == single["flags_per_episode"]
        assert multi["subgoal_rates"] == single["subgoal_rates"]
        assert {"is_grasped", "is_obj_placed", "success"} <= set(single["subgoal_rates"])
        assert single["subgoal_rates"]["success"] == single["success_rate"]
        # every episode's frames, step by step: a fingerprint of the whole episode, not a constant field
        assert len(multi["recordings"]) == len(single["recordings"]) == 3
        for ours, theirs in zip(multi["recordings"], single["recordings"]):
            assert ours.seed == theirs.seed and ours.flags == theirs.flags
            assert torch.equal(ours.cameras["base_camera"], theirs.cameras["base_camera"])
        first, second = (r.cameras["base_camera"] for r in single["recordings"][:2])
        assert not torch.equal(first, second)  # seeds differ

    def test_the_policy_reads_the_proprio_entries_it_was_trained_on(self):
        torch.manual_seed(0)
        policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"),
                                    action_dim=4, proprio_dim=16, proprio=["qpos", "tcp_pose"])
        assert policy_env_kwargs(policy, {"max_episode_steps": 3}) == {"proprio": ["qpos", "tcp_pose"], "max_episode_steps": 3}
        result = evaluate(policy, "PickCube", episodes=1, seed=1000003, progress=False, env_kwargs=dict(max_episode_steps=3))
        assert result["episodes"] == 1  # the env built a 16-entry state: the task's 20-entry one fails the policy's size check


class TestEvaluateSuite:
    def test_blocks_seeds_phrasings_and_means(self, monkeypatch):
        """The arithmetic around evaluate: each task's episodes split over its phrasings in contiguous seed
        blocks, the env told each phrasing, the first `record` episodes recorded over all blocks, and the
        per-task and mean rates weighted by episodes. (evaluate itself is exercised with the real simulator above.)"""
        import crl.evaluation as evaluation
        from crl.envs import get_task

        calls = []

        def fake(policy, task, *, episodes, seed, env_kwargs, record=0, progress=True, **kwargs):
            calls.append(dict(task=task, episodes=episodes, seed=seed, instruction=env_kwargs["instruction"], record=record))
            wins = [s % 2 == 0 for s in range(seed, seed + episodes)] if task == "PickBlueCube" else [False] * episodes
            return {"success_rate": sum(wins) / episodes, "success_at_end": 0.0, "episodes": episodes, "mean_episode_length": 10.0,
                    "policy_latency_ms": 1.0, "seeds": list(range(seed, seed + episodes)), "success_per_episode": wins,
                    "flags_per_episode": [{"success": w} for w in wins], "recordings": [f"rec{seed + i}" for i in range(record)]}

        monkeypatch.setattr(evaluation, "evaluate", fake)
        policy = type("P", (), {"config": type("C", (), {"camera_views": None, "proprio": None})()})()
        result = evaluation.evaluate_suite(policy, ["PickBlueCube", "StackRedOnYellow"], episodes=5, instructions="heldout",
                                           seed=100, record=3)
        blue = get_task("PickBlueCube").heldout_instructions
        assert [(c["task"], c["seed"], c["episodes"], c["instruction"]) for c in calls[:2]] == [
            ("PickBlueCube", 100, 2, blue[0]), ("PickBlueCube", 102, 3, blue[1])]
        assert [c["record"] for c in calls] == [2, 1, 0, 0] and result["recordings"] == ["rec100", "rec101", "rec102"]
        assert result["tasks"]["PickBlueCube"]["success_rate"] == 3 / 5  # seeds 100, 102, 104
        assert result["tasks"]["PickBlueCube"]["phrasings"] == {blue[0]: 0.5, blue[1]: 2 / 3}
        assert result["success_rate"] == (3 / 5 + 0) / 2 and result["episodes"] == 10
        assert result["subgoal_rates"] == {"PickBlueCube_success": 3 / 5, "StackRedOnYellow_success": 0.0}
        with pytest.raises(ValueError, match="episodes=0 must be >= 1"):
            evaluation.evaluate_suite(policy, "ColorSuite", episodes=0)
