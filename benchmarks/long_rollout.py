"""Memory over a long closed loop: resident memory every 1,000 steps of policy + env.

One RGB env of the task and the chunked closed-loop actor (the CPU model with random weights, or a
trained checkpoint), stepped as a collector steps them (``step_and_maybe_reset``: episodes end and
restart, nothing is kept), for 10,000 steps. A leak in the env wrapper, the actor's chunk queue or
the simulator shows as growth after warm-up (the first ``--every`` steps: allocator pools, the
renderer's caches). Prints a table and writes JSON.

    python benchmarks/long_rollout.py [--task PickCube] [--steps 10000] [--every 1000] [--checkpoint DIR]
                                      [--output outputs/benchmarks/long_rollout.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import psutil  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from crl.envs import get_task, make_env  # noqa: E402
from crl.evaluation import policy_env_kwargs  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules import CompressorVLAPolicy  # noqa: E402
from crl.modules.factory import load_config_group, policy_from_config  # noqa: E402
from crl.modules.policy import make_closed_loop_actor, with_init_tracker  # noqa: E402

#: the growth after warm-up this benchmark accepts (issue 12)
LIMIT = 0.05


def load_policy(task: str, checkpoint: str | None) -> CompressorVLAPolicy:
    if checkpoint:
        from crl.pipeline import resolve_policy_dir

        return CompressorVLAPolicy.from_pretrained(resolve_policy_dir(checkpoint))
    torch.manual_seed(0)
    spec = get_task(task)
    probe = make_env(task, image_size=64)
    proprio_dim = probe.observation_spec["observation", "state"].shape[-1]
    probe.close()
    return policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"),
                              action_dim=4 * spec.num_agents, proprio_dim=proprio_dim,
                              proprio=list(spec.proprio) if spec.proprio else None, camera_views=spec.camera_views)


def run(task: str, steps: int, every: int, checkpoint: str | None = None, progress: bool = True) -> dict:
    if steps < 2 * every or every < 1:
        raise ValueError(f"--steps={steps} --every={every}: need every >= 1 and at least two intervals after warm-up")
    policy = load_policy(task, checkpoint).eval()
    env = with_init_tracker(make_env(task, image_size=policy.config.vision.image_size, cameras=policy.config.cameras,
                                     **policy_env_kwargs(policy)))
    actor = make_closed_loop_actor(policy)
    process = psutil.Process()
    samples, episodes = [{"step": 0, "rss_mib": process.memory_info().rss / 2**20, "s": 0.0}], 0
    start = time.perf_counter()
    try:
        td = env.reset()
        with torch.no_grad():
            for step in tqdm(range(1, steps + 1), desc=f"closed loop on {task}", disable=not progress):
                td, td_next = env.step_and_maybe_reset(actor(td))
                episodes += int(td["next", "done"].any())
                td = td_next
                if step % every == 0:
                    samples.append({"step": step, "rss_mib": process.memory_info().rss / 2**20,
                                    "s": time.perf_counter() - start})
    finally:
        env.close()
    warm = samples[1]["rss_mib"]  # after the first interval
    growth = (samples[-1]["rss_mib"] - warm) / warm
    return {"task": task, "steps": steps, "every": every, "episodes": episodes, "checkpoint": checkpoint,
            "samples": samples, "warm_rss_mib": warm, "final_rss_mib": samples[-1]["rss_mib"],
            "growth_after_warmup": growth, "limit": LIMIT, "within_limit": growth < LIMIT,
            "steps_per_s": steps / (time.perf_counter() - start), "torch_threads": torch.get_num_threads()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--every", type=int, default=1_000)
    parser.add_argument("--checkpoint", default=None, help="a policy or run directory; default: random weights")
    parser.add_argument("--output", default=str(ROOT / "outputs" / "benchmarks" / "long_rollout.json"))
    args = parser.parse_args(argv)
    get_task(args.task)  # an unknown task, before anything is built
    result = run(args.task, args.steps, args.every, args.checkpoint)
    print(f"{'step':>7}  {'RSS MiB':>8}  {'s':>7}")
    for sample in result["samples"]:
        print(f"{sample['step']:>7}  {sample['rss_mib']:>8.1f}  {sample['s']:>7.1f}")
    print(f"growth after warm-up (step {args.every} -> {args.steps}): {result['growth_after_warmup']:+.2%} "
          f"({'within' if result['within_limit'] else 'OVER'} the {LIMIT:.0%} limit); {result['episodes']} episodes, "
          f"{result['steps_per_s']:.1f} steps/s")
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(output, json.dumps(result, indent=2))
    print(f"wrote {output}")
    return result


if __name__ == "__main__":
    main()
