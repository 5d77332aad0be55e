"""Does the expert's geometric "holding" test agree with ManiSkill's contact test on the states a policy reaches?

The experts judge a grasp from poses and finger positions (a state-only copy has no contacts), and
a DAgger label is only as good as that judgement: where the policy holds the cube but the expert
thinks it does not, the label says "let go and grasp again". This runs a trained policy closed-loop
on the live simulator and, at every step, compares the expert's ``holding`` with ManiSkill's
``agent.is_grasping`` (contact forces, valid in the live env). Reports the steps where only one of
them says "held", and for those the cube's offset in the TCP's frame and the gripper's opening.

    python experiments/expert_holding.py --env StackCube --policy runs/bc/StackCube-stc_src-seed0 [--episodes 12] [--first-seed 500]
                                        [--output outputs/benchmarks/expert_holding.json]

Pick tasks (``cube``) and StackCube (``cubeA``, the one carried) are supported.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from crl.io import write_text_atomic  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True, help="the task the policy was trained on (PickCube, StackCube, a Pick colour task)")
    parser.add_argument("--policy", required=True, help="a policy directory or a run directory (its last policy)")
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--first-seed", type=int, default=500)
    parser.add_argument("--output", default="outputs/benchmarks/expert_holding.json")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes} must be >= 1")
    warnings.filterwarnings("ignore")
    from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

    from crl.envs import ManiSkillEnv
    from crl.evaluation import policy_env_kwargs
    from crl.experts import make_expert
    from crl.modules import CompressorVLAPolicy
    from crl.modules.policy import make_closed_loop_actor, with_init_tracker
    from crl.pipeline import resolve_policy_dir

    policy_dir = resolve_policy_dir(args.policy)
    policy = CompressorVLAPolicy.from_pretrained(policy_dir).eval()
    task = args.env
    env = with_init_tracker(ManiSkillEnv(task, image_size=policy.config.vision.image_size, cameras=list(policy.config.cameras),
                                         **policy_env_kwargs(policy)))
    base = env.base_env._env.unwrapped
    expert = make_expert(env.base_env.task.env_id)
    cube_name = "cubeA" if hasattr(base, "cubeA") else "cube"
    counts, disagreements = {"both": 0, "contact_only": 0, "expert_only": 0, "steps": 0}, []

    def compare(_env, _td) -> None:
        cube = getattr(base, cube_name)
        contact, geometric = bool(base.agent.is_grasping(cube)[0]), expert.holding(base, cube)
        counts["steps"] += 1
        counts["both"] += contact and geometric
        if contact != geometric:
            counts["contact_only" if contact else "expert_only"] += 1
            tcp = base.agent.tcp.pose
            local = quaternion_to_matrix(tcp.q[0].float()).T @ (cube.pose.p[0].float() - tcp.p[0].float())
            disagreements.append({"contact": contact, "cube_in_tcp_frame_m": [round(float(v), 4) for v in local],
                                  "gripper_width_m": round(expert.gripper_width(base), 4)})

    actor, successes = make_closed_loop_actor(policy), 0
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        env.set_seed(seed)
        with torch.no_grad():
            out = env.rollout(env.base_env.task.max_episode_steps, actor, break_when_any_done=True, callback=compare)
        successes += bool(out["next", "success"].any())
    env.close()
    result = {"policy": str(policy_dir), "task": task, "episodes": args.episodes, "first_seed": args.first_seed,
              "policy_success": successes / args.episodes, **counts, "disagreements": disagreements}
    print(f"{task}: {counts['steps']} steps of {args.episodes} episodes; grasped by both tests {counts['both']}, "
          f"by contact only {counts['contact_only']}, by the expert's geometry only {counts['expert_only']}")
    write_text_atomic(args.output, json.dumps(result, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
