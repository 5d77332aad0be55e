"""Does the policy's action follow the instruction? The same frame under each pick instruction, where the chunk heads.

    python benchmarks/instruction_following.py --checkpoint runs/bc/ColorSuite-stc_src-seed0 [more runs ...]
        [--scenes 40] [--instructions train|heldout] [--template "grab the {synonym} block and bring it to the target" ...]
        [--output outputs/benchmarks/instruction_following.json]

A rollout's success mixes two things: choosing the named cube and handling it. This separates the first.
Scenes are the colour suite at reset (seeds from the evaluation base, disjoint from the demos); since
the suite's v2 scenes, one seed is the same four cubes under every task, so the frame and the proprio
are identical and only the instruction differs. For each scene and each cube, the policy is given
``Pick<Colour>Cube``'s first phrasing of the set and predicts its first chunk; the chunk's summed xy
motion (``pd_ee_delta_pos``: the end effector's translation in the robot's base frame, aligned with the
world's) is compared with the direction from the TCP to each cube. Printed per checkpoint:

- top-1: how often the cube the motion points at most directly (highest cosine) is the named one
  (chance 25%: a policy that ignores the instruction points every instruction at the same cube);
- cosine: the mean cosine between the motion and the direction to the named cube;
- change: the mean absolute difference between the normalised chunks of two instructions on the
  same frame (0: the instruction changes nothing).

The scripted expert's own first chunk (8 steps on each task's env) is the reference row (``--no-expert``
skips it): it reads the named cube's pose, so its top-1 says how well this measure can score at all.
``--template`` (repeatable) replaces the phrasing set by phrasings of your own, one row per template and
checkpoint, all on the same frames: ``{colour}`` is the named cube's palette word, ``{synonym}`` its
held-out synonym (``COLOR_SYNONYMS``). Changing one word of a held-out paraphrase at a time says which
word the policy fails to read (e.g. the colour synonym, against the verb or the noun).

Works for every compressor variant (``none`` and ``no_guidance`` too), unlike the attention maps of
``experiments/attention_named.py``. Writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from itertools import combinations
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from crl import keys  # noqa: E402
from crl.envs import get_task, make_env  # noqa: E402
from crl.envs.tasks import COLOR_SYNONYMS, color_tasks  # noqa: E402
from crl.evaluation import EVAL_SEED_BASE, policy_env_kwargs  # noqa: E402
from crl.experts import make_expert  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules import CompressorVLAPolicy  # noqa: E402
from crl.pipeline import resolve_policy_dir  # noqa: E402

PICK_TASKS = tuple(name for name in color_tasks() if name.startswith("Pick"))  # one per palette colour
EXPERT_STEPS = 8


def scene_geometry(env) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The TCP's xy and every cube's xy (world frame) of the env's current scene."""
    base = env._env.unwrapped
    return base.agent.tcp.pose.p[0, :2].clone(), {c: cube.pose.p[0, :2].clone() for c, cube in base.cubes.items()}


def pointing(motion: torch.Tensor, tcp: torch.Tensor, cubes: dict[str, torch.Tensor], named: str) -> tuple[float, float]:
    """(top-1, cosine): is ``named`` the cube the xy ``motion`` points at most directly, and its cosine."""
    cosines = {c: float(torch.nn.functional.cosine_similarity(motion, xy - tcp, dim=0)) for c, xy in cubes.items()}
    return float(max(cosines, key=cosines.get) == named), cosines[named]


def summarise(rows: list[tuple[float, float]], changes: list[float]) -> dict:
    n = len(rows)
    return {"top1": sum(r[0] for r in rows) / n, "cosine": sum(r[1] for r in rows) / n,
            "change": sum(changes) / len(changes) if changes else None, "pairs": n}


def template_phrases(template: str) -> dict[str, str]:
    """Each pick task's instruction from ``template``: ``{colour}`` its palette word, ``{synonym}`` its
    held-out synonym; a template naming neither, or any other field, is an error."""
    if "{colour}" not in template and "{synonym}" not in template:
        raise ValueError(f"--template {template!r} names no cube: put {{colour}} or {{synonym}} in it")
    phrases = {}
    for task in PICK_TASKS:
        colour = color_tasks()[task][0]
        try:
            phrases[task] = template.format(colour=colour, synonym=COLOR_SYNONYMS[colour])
        except (KeyError, IndexError) as error:
            raise ValueError(f"--template {template!r}: unknown field {error}; expected {{colour}} or {{synonym}}") from None
    return phrases


def measure_policy(policy: CompressorVLAPolicy, scenes: int, which: str | list[dict[str, str]],
                   seed_base: int = EVAL_SEED_BASE) -> dict | list[dict]:
    """The policy's first chunk under each pick instruction on ``scenes`` frames at reset (seeds from
    ``seed_base``: held-out by default; 0 gives the demos' own scenes). ``which``: a phrasing set
    (each task's first phrasing of it; one summary), or a list of task -> instruction maps (one summary
    each, measured on the same frames)."""
    size = policy.config.vision.image_size
    colour = {t: color_tasks()[t][0] for t in PICK_TASKS}
    sets = [{t: get_task(t).phrasings(which)[0] for t in PICK_TASKS}] if isinstance(which, str) else which
    env = make_env(PICK_TASKS[0], image_size=size, cameras=list(policy.config.cameras), **policy_env_kwargs(policy))
    rows, changes = [[] for _ in sets], [[] for _ in sets]
    try:
        for index in range(scenes):
            td = env.reset(seed=seed_base + index)  # the same scene under every task (v2 scenes)
            tcp, cubes = scene_geometry(env)
            for phrase, set_rows, set_changes in zip(sets, rows, changes):
                chunks = {}
                for task in PICK_TASKS:
                    out = policy(td.clone().set(keys.INSTRUCTION_KEY, phrase[task]))
                    chunks[task] = out[keys.ACTION_CHUNK_NORMALIZED_KEY]
                    set_rows.append(pointing(out[keys.ACTION_CHUNK_KEY][:, :2].sum(0), tcp, cubes, colour[task]))
                set_changes += [float((chunks[a] - chunks[b]).abs().mean()) for a, b in combinations(PICK_TASKS, 2)]
    finally:
        env.close()
    summaries = [summarise(r, c) for r, c in zip(rows, changes)]
    return summaries[0] if isinstance(which, str) else summaries


def measure_expert(scenes: int) -> dict:
    """The scripted expert's first :data:`EXPERT_STEPS` actions on each task's own env, same seeds."""
    rows = []
    for task in PICK_TASKS:
        env, expert = make_env(task, obs_mode="state"), make_expert(get_task(task).env_id)
        try:
            for index in range(scenes):
                td = env.reset(seed=EVAL_SEED_BASE + index)
                tcp, cubes = scene_geometry(env)
                motion = torch.zeros(2)
                for _ in range(EXPERT_STEPS):
                    action = expert(env._env).float()
                    motion += action[:2]
                    td = env.step(td.set(keys.ACTION_KEY, action))["next"]
                rows.append(pointing(motion, tcp, cubes, color_tasks()[task][0]))
        finally:
            env.close()
    return summarise(rows, [])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="*", default=[], help="run directories or policy directories")
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--instructions", choices=("train", "heldout"), default="train")
    parser.add_argument("--template", action="append", default=[],
                        help="a phrasing with {colour} or {synonym} for the named cube, instead of --instructions (repeatable)")
    parser.add_argument("--no-expert", action="store_true", help="skip the scripted expert's reference row")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/instruction_following.json"))
    args = parser.parse_args()
    if args.scenes < 1:
        parser.error(f"--scenes={args.scenes} must be >= 1")
    if not args.checkpoint and args.no_expert:
        parser.error("nothing to measure: give --checkpoint, or drop --no-expert")
    try:
        templates = {t: template_phrases(t) for t in args.template}
    except ValueError as error:
        parser.error(str(error))
    policies = [(path, resolve_policy_dir(path)) for path in args.checkpoint]  # a wrong path fails before any simulator
    torch.set_grad_enabled(False)
    rows = []
    if not args.no_expert:
        rows.append({"checkpoint": "scripted expert", "variant": None, **measure_expert(args.scenes)})
    for path, directory in policies:
        policy = CompressorVLAPolicy.from_pretrained(directory).eval()
        meta = {"checkpoint": str(directory), "variant": policy.config.compressor.variant,
                "pretrained_text_encoder": policy.config.text_encoder.enabled}  # a loaded policy keeps the encoder, not its source name
        if templates:
            for template, summary in zip(templates, measure_policy(policy, args.scenes, list(templates.values()))):
                rows.append({**meta, "template": template, "instructions": templates[template], **summary})
        else:
            rows.append({**meta, **measure_policy(policy, args.scenes, args.instructions)})
    phrasings = "templates" if templates else f"{args.instructions} phrasings"
    print(f"\n{args.scenes} scenes x {len(PICK_TASKS)} pick instructions ({phrasings}); chance top-1 25%")
    print(f"{'checkpoint':<56} {'top-1':>6} {'cosine':>7} {'change':>7}  template")
    for row in rows:
        change = "" if row["change"] is None else f"{row['change']:7.3f}"
        print(f"{row['checkpoint'][-56:]:<56} {row['top1']:6.0%} {row['cosine']:7.2f} {change:>7}  {row.get('template', '')}")
    write_text_atomic(args.output, json.dumps({"scenes": args.scenes, "instructions": "templates" if templates else args.instructions,
                                               "seed_base": EVAL_SEED_BASE, "rows": rows}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
