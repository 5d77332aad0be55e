"""What a residual fine-tuning run's critics have learnt, from its last checkpoint: values and their action gradient.

The residual's actor improves only through the critics' dependence on the action (SAC's actor term is the
gradient of ``min_i Q_i(s, a)`` in ``a``). This reads a run's ``last/`` (the agent and the replay buffer it
saved, ``scripts/finetune.py``'s checkpoint) and reports, over its online rows and its demo rows (the expert's
episodes through the residual env):

- the critics' value (their minimum) of each row's own action, apart for the rows that end in success;
- the same with the residual set to 0 (the BC policy's action), to the actor's deterministic residual, and
  with each row's action moved by ``--perturb`` (Gaussian, clipped to the bound): how far the value moves
  when the action does, against how far it lies between online and demo states;
- the mean absolute gradient of the value in the residual at each row's action (normalised action units).

No simulation: the critics and rows as saved.

    python benchmarks/residual_critic.py --run runs/finetune/StackCube-s3 \
        [--output benchmarks/results/residual_critic-StackCube-anchor.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from crl import keys  # noqa: E402
from crl.finetune.agent import critic_values  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402


def with_action(rows, action: torch.Tensor):
    return rows.clone(False).set(keys.ACTION_KEY, action)


def describe(agent, rows, *, perturb: float, generator: torch.Generator) -> dict:
    action = rows.get(keys.ACTION_KEY)
    terminal = rows.get(("next", keys.TERMINATED_KEY)).reshape(-1)
    with torch.no_grad():
        own = critic_values(agent.loss, rows)
        zero = critic_values(agent.loss, with_action(rows, torch.zeros_like(action)))
        noise = torch.randn(action.shape, generator=generator) * perturb
        moved = critic_values(agent.loss, with_action(rows, (action + noise).clamp(-1, 1)))
        params = agent.actor.module[0](rows.select(*agent.actor.module[0].in_keys).copy())
        mean = params.get("loc").tanh()
        actor = critic_values(agent.loss, with_action(rows, mean))
    grad_action = action.clone().requires_grad_(True)
    critic_values(agent.loss, with_action(rows, grad_action)).sum().backward()
    return {
        "rows": int(rows.shape[0]), "success_rows": int(terminal.sum()),
        "q": float(own.mean()), "q_success_rows": float(own[terminal].mean()) if terminal.any() else None,
        "q_other_rows": float(own[~terminal].mean()) if (~terminal).any() else None,
        "q_zero_residual": float(zero.mean()), "q_actor_residual": float(actor.mean()),
        "q_perturbed": float(moved.mean()), "q_change_perturbed_abs": float((moved - own).abs().mean()),
        "q_change_actor_abs": float((actor - zero).abs().mean()),
        "dq_da_abs": float(grad_action.grad.abs().mean()), "actor_residual_abs": float(mean.abs().mean()),
    }


def main(argv: list[str] | None = None) -> dict:
    from tensordict import TensorDict

    from crl.finetune import ResidualAgent

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a scripts/finetune.py run directory (its last/ is read)")
    parser.add_argument("--perturb", type=float, default=0.5, help="std of the Gaussian added to each row's residual")
    parser.add_argument("--max-rows", type=int, default=20_000, help="rows of each buffer read (the last stored; 0: all)")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/residual_critic.json"))
    args = parser.parse_args(argv)
    last = args.run / "last"
    if not (last / "policy").is_dir() or not (last / "replay").is_dir():
        raise FileNotFoundError(f"--run {args.run}: expected a fine-tuning run's checkpoint at {last} (policy/ and replay/ there)")
    if not args.perturb > 0 or args.max_rows < 0:
        raise ValueError(f"--perturb {args.perturb} must be > 0 and --max-rows {args.max_rows} >= 0")
    agent = ResidualAgent.from_pretrained(last / "policy")
    generator = torch.Generator().manual_seed(0)
    result = {"run": str(args.run), "perturb": args.perturb, "gamma": agent.config.gamma, "alpha": agent.config.alpha}
    for name in ("online", "demos"):
        stored = last / "replay" / name / "rows"
        if not stored.is_dir():
            result[name] = None
            continue
        rows = TensorDict.load_memmap(stored)
        rows = rows[-args.max_rows:] if args.max_rows else rows
        result[name] = describe(agent, rows.clone(), perturb=args.perturb, generator=generator)
        r = result[name]
        print(f"{name}: {r['rows']} rows, Q {r['q']:.2f} (success rows {r['q_success_rows']}); residual 0 -> actor's: "
              f"|dQ| {r['q_change_actor_abs']:.3f}; +N(0, {args.perturb}): |dQ| {r['q_change_perturbed_abs']:.3f}; "
              f"|dQ/da| {r['dq_da_abs']:.3f}")
    if result.get("online") and result.get("demos"):
        result["q_demo_minus_online"] = result["demos"]["q"] - result["online"]["q"]
        print(f"demo rows' value above the online rows': {result['q_demo_minus_online']:.2f}")
    args.output.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.output, json.dumps(result, indent=2))
    print(f"wrote {args.output}")
    return result


if __name__ == "__main__":
    main()
