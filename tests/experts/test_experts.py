"""Scripted experts on the real simulator: they solve each task from reset and from where another policy left it,
and their chunk labels are what they then do."""

import pytest
import torch

from crl import keys
from crl.envs import ManiSkillEnv
from crl.experts import EXPERTS, ExpertLabeller, PickCubeExpert, check_expert, make_expert, scene_state
from crl.experts.labeller import CONTROLLER_TARGETS

TASKS = ["PickCube", "StackCube", "PushCube", "PegInsertionSide"]


def run_expert(env, expert, seed, random_steps=0, generator=None):
    """Steps until success (or the limit) after ``random_steps`` uniform random actions; returns (success, steps)."""
    env.set_seed(seed)
    td = env.reset()
    for t in range(env.task.max_episode_steps):
        random = t < random_steps
        action = torch.rand(env.action_spec.shape, generator=generator) * 2 - 1 if random else expert(env._env)
        td = env.step(td.set(keys.ACTION_KEY, action))["next"]
        if not random and td[keys.SUCCESS_KEY].item():
            return True, t + 1
    return False, env.task.max_episode_steps


@pytest.fixture(scope="module", params=[pytest.param(t, marks=pytest.mark.slow) if t == "PegInsertionSide" else t for t in TASKS])  # Peg: 20-30 s a case
def task_env(request):
    env = ManiSkillEnv(request.param, obs_mode="state")
    yield request.param, env
    env.close()


class TestPandaExperts:
    def test_solves_held_out_seeds_from_reset(self, task_env):
        task, env = task_env
        expert = make_expert(env.task.env_id)
        results = []
        for seed in (1_000_000, 1_000_001, 1_000_002):
            results.append(run_expert(env, expert, seed))
            if task == "PegInsertionSide":  # its subgoals (crl.envs.subgoals) are reached on the way
                assert env.episode_flags["is_peg_grasped"] and env.episode_flags["is_peg_pre_inserted"]
        assert all(ok for ok, _ in results), f"{task} expert failed from reset: {results}"
        # with room to spare (PegInsertionSide: 109 of 150 steps on seed 1,000,000)
        assert max(steps for _, steps in results) <= 0.75 * env.task.max_episode_steps

    def test_takes_over_after_random_actions(self, task_env):
        task, env = task_env
        expert, generator = make_expert(env.task.env_id), torch.Generator().manual_seed(0)
        results = [run_expert(env, expert, seed, random_steps=20, generator=generator) for seed in (1_000_003, 1_000_004)]
        assert all(ok for ok, _ in results), f"{task} expert failed to take over after 20 random steps: {results}"

    def test_random_actions_alone_do_not_succeed(self, task_env):
        """The take-over test means something only if the random prefix does not solve the task itself."""
        task, env = task_env
        generator = torch.Generator().manual_seed(0)
        env.set_seed(1_000_003)
        td = env.reset()
        for _ in range(20):
            td = env.step(td.set(keys.ACTION_KEY, torch.rand(env.action_spec.shape, generator=generator) * 2 - 1))["next"]
            assert not td[keys.SUCCESS_KEY].item()
        assert not env.episode_flags.get("is_peg_pre_inserted", False)

    def test_every_task_has_an_expert_in_its_control_mode(self):
        from crl.envs import TASKS

        from crl.envs.tasks import COLOR_TASK_VERSION, color_tasks

        assert sorted(EXPERTS) == sorted(["PickCube-v1", "PushCube-v1", "StackCube-v1", "PegInsertionSide-v1", "TwoRobotPickCube-v1",
                                          "TwoRobotPickCubeGoal-v1", "TwoRobotStackCube-v1", *(f"{n}-{COLOR_TASK_VERSION}" for n in color_tasks())])
        assert {name: task.control_mode for name, task in TASKS.items() if EXPERTS[task.env_id].control_mode != task.control_mode} == {}

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="no scripted expert for PlugCharger-v1; experts exist for"):
            make_expert("PlugCharger-v1")
        with pytest.raises(ValueError, match="the PegInsertionSide-v1 expert acts in pd_ee_delta_pose, not control_mode=pd_ee_delta_pos"):
            check_expert("PegInsertionSide-v1", "pd_ee_delta_pos")
        with pytest.raises(ValueError, match=r"gain=0 must be in \(0, 2\]"):
            PickCubeExpert(gain=0)
        env = ManiSkillEnv("PushCube", obs_mode="state")
        try:
            with pytest.raises(ValueError, match=r"PickCubeExpert solves \['PickCube-v1', 'PickRedCube-v2', .*\], not PushCube-v1"):
                PickCubeExpert()(env._env)
        finally:
            env.close()


class TestExpertLabeller:
    @pytest.mark.slow  # 20-40 s of expert episodes in the simulator
    def test_label_is_what_the_expert_then_does_in_the_live_env(self):
        """A chunk computed on the state-only copy equals the expert's next actions in the (rendering) env itself
        (seed 1,000,000 grasps at step 17 and succeeds at ~27)."""
        env = ManiSkillEnv("PickCube", image_size=64)
        labeller = ExpertLabeller("PickCube", chunk_size=8)
        expert = make_expert("PickCube-v1")
        try:
            env.set_seed(1_000_000)
            td = env.reset()
            grippers = []
            for start in (0, 8, 16):  # reach, descend, grasp (the gripper closing) and carry
                label = labeller.label(scene_state(env._env.unwrapped))
                executed = []
                for _ in range(8):
                    executed.append(expert(env._env))
                    td = env.step(td.set(keys.ACTION_KEY, executed[-1]))["next"]
                # the copy's physics drifts by ~1e-4 (solver warm starts are not part of a state): 0.1 mm
                assert torch.allclose(label[keys.ACTION_CHUNK_KEY], torch.stack(executed), atol=1e-3), f"chunk at step {start}"
                assert not label[keys.ACTION_IS_PAD_KEY].any()
                grippers += [float(a[3]) for a in executed]
        finally:
            env.close()
            labeller.close()
        assert grippers[0] == 1 and grippers[-1] == -1, "the labelled steps span the grasp (gripper open, then closed)"

    def test_steps_after_success_are_padding(self):
        env = ManiSkillEnv("PushCube", obs_mode="state")
        labeller = ExpertLabeller("PushCube", chunk_size=8)
        expert = make_expert("PushCube-v1")
        try:
            ok, steps = run_expert(env, expert, 1_000_000)
            assert ok
            env.set_seed(1_000_000)
            td = env.reset()
            for _ in range(steps - 3):  # three expert steps before success
                td = env.step(td.set(keys.ACTION_KEY, expert(env._env)))["next"]
            label = labeller.label(env._env.unwrapped.get_state_dict())
        finally:
            env.close()
            labeller.close()
        assert label[keys.ACTION_IS_PAD_KEY].tolist() == [False] * 3 + [True] * 5
        assert label["expert_success"].item()
        chunk = label[keys.ACTION_CHUNK_KEY]
        assert torch.equal(chunk[3:], chunk[2:3].expand(5, -1))  # pads repeat the last action

    @pytest.mark.slow  # 20-40 s of expert episodes in the simulator
    def test_peg_labels_rebuild_the_episodes_peg_and_box_and_take_the_arms_target(self):
        """PegInsertionSide builds a new peg and box at every reset: the copy builds the live episode's own
        (from its seed) and takes the arm controller's last target (the expert corrects the hand's sag under
        the peg from it), so a label is what the expert then does in the live env, in two episodes with
        different pegs, through the grasp and the carry; without the target the carry's label is not."""
        env = ManiSkillEnv("PegInsertionSide", obs_mode="state")
        labeller = ExpertLabeller("PegInsertionSide", chunk_size=8)
        expert = make_expert("PegInsertionSide-v1")
        sizes, target_mattered = [], False
        try:
            for seed in (1_000_000, 1_000_001):
                env.set_seed(seed)
                td = env.reset()
                with pytest.raises(ValueError, match="PegInsertionSide-v1 builds new objects at every reset: label scene_state"):
                    labeller.label(env._env.unwrapped.get_state_dict())
                grippers, done = [], False
                for start in range(0, 112, 8):  # to success (the expert takes 110 and 88 steps on these seeds)
                    state = scene_state(env._env.unwrapped)
                    without_target = labeller.label({**state, CONTROLLER_TARGETS: {}})[keys.ACTION_CHUNK_KEY]
                    label = labeller.label(state)
                    executed = []
                    for _ in range(8 - int(label[keys.ACTION_IS_PAD_KEY].sum())):
                        executed.append(expert(env._env))
                        td = env.step(td.set(keys.ACTION_KEY, executed[-1]))["next"]
                    done = td[keys.SUCCESS_KEY].item()
                    executed += executed[-1:] * (8 - len(executed))  # the label's padding repeats its last action
                    chunk, executed = label[keys.ACTION_CHUNK_KEY], torch.stack(executed)
                    # the first action from the same state exactly, wherever the episode is
                    assert torch.allclose(chunk[0], executed[0], atol=1e-5), f"seed {seed}, step {start}"
                    if start < 24:  # the rest of the chunk too, until the fingers close on the peg; after that the copy
                        # drifts: any state write (even set_qpos of the same joints) perturbs the held peg (most likely
                        # the solver's finger-peg contact cache is dropped) and the expert follows its slip (measured by a chunk's last
                        # step: 0.002-0.05 of an action during the carry, up to 0.14 (1.4 cm, 14 mrad) in the push)
                        assert torch.allclose(chunk, executed, atol=1e-3), f"seed {seed}, steps {start}-{start + 7}"
                    target_mattered |= not torch.allclose(without_target[0], executed[0], atol=1e-3)
                    grippers += [float(a[6]) for a in executed]
                    if done:
                        break
                assert done, f"seed {seed}: the expert succeeds in the live env"
                assert torch.equal(labeller._sim.unwrapped.peg_half_sizes, env._env.unwrapped.peg_half_sizes)
                sizes.append(env._env.unwrapped.peg_half_sizes.clone())
                assert grippers[0] == 1 and grippers[-1] == -1, "the labelled steps span the grasp and the carry"
        finally:
            env.close()
            labeller.close()
        assert not torch.equal(*sizes), "two episodes, two pegs"
        assert target_mattered, "the arm's target changed no label: the test would pass without it"  # 0.06-0.09 in the push

    def test_bad_chunk_size(self):
        with pytest.raises(ValueError, match="chunk_size=0 must be >= 1"):
            ExpertLabeller("PickCube", chunk_size=0)


class TestTwoRobotExperts:
    """Not in the registry yet (no expert demos for two arms: issue 16); they act from state like the Panda experts."""

    def test_stacks_through_a_hand_over(self):
        from crl.experts.bimanual import TwoRobotStackCubeExpert

        env = ManiSkillEnv("TwoRobotStackCube", obs_mode="state")
        expert = TwoRobotStackCubeExpert()
        base = env._env.unwrapped
        try:
            env.set_seed(1_000_002)
            td, b_crossed = env.reset(), False
            for _ in range(env.task.max_episode_steps):
                td = env.step(td.set(keys.ACTION_KEY, expert(env._env)))["next"]
                b_crossed |= bool(base.cubeB.pose.p[0, 1] < -0.03)  # the green cube on the left arm's side
                if td[keys.SUCCESS_KEY].item():
                    break
            assert td[keys.SUCCESS_KEY].item() and b_crossed
            assert env.episode_flags["is_cubeA_on_cubeB"] and env.episode_flags["cubeB_placed"]
        finally:
            env.close()

    def test_hands_the_cube_over_through_the_table(self):
        from crl.experts.bimanual import TwoRobotPickCubeExpert

        env = ManiSkillEnv("TwoRobotPickCube", obs_mode="state", max_episode_steps=150)
        expert = TwoRobotPickCubeExpert()
        base = env._env.unwrapped
        try:
            for seed in (1_000_000, 1_000_001):
                env.set_seed(seed)
                td, crossed = env.reset(), False
                for _ in range(150):
                    action = expert(env._env)
                    assert action.shape == (8,) and action.abs().max() <= 1
                    td = env.step(td.set(keys.ACTION_KEY, action))["next"]
                    crossed |= bool(base.cube.pose.p[0, 1] > 0.05)  # on the right arm's side
                    if td[keys.SUCCESS_KEY].item():
                        break
                assert td[keys.SUCCESS_KEY].item() and crossed, seed
                assert base.right_agent.is_static(0.2).item()  # the right arm holds the cube still at the goal
        finally:
            env.close()
