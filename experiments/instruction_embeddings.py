"""Does a held-out paraphrase land near its own task's instructions? ``L_pooled`` of each encoder, side by side.

    python experiments/instruction_embeddings.py [--suite ColorSuite] [--checkpoint runs/bc/ColorSuite-stc_src-seed0/policy ...]
        [--output outputs/benchmarks/instruction_embeddings.json]

For every task of the suite, each held-out paraphrase's ``L_pooled`` (the instruction vector the
compressor is guided by) is compared by cosine similarity with every training phrasing of every
task. Printed per encoder:
- nearest-task accuracy: the fraction of held-out paraphrases whose most similar training phrasing
  belongs to their own task (chance: 1 / number of tasks);
- margin: mean over paraphrases of (best similarity to an own-task phrasing) - (best to another task's).

Encoders: the default policy's (random LLM input embeddings of the byte-level tokenizer), the same
with ``text_encoder.pretrained=all-minilm-l6-v2`` (its projector is random at init, so the raw
mean-pooled MiniLM features are also shown), and any trained ``--checkpoint`` (what the policy
actually learnt). This is a property of the embeddings, not a success rate: a policy can still
ignore a well-placed vector, or act well from a poorly placed one.

Colour readout (the suite's held-out gap is its colour synonyms:
``benchmarks/results/instruction_following-words-colorpick-128px.json``; :func:`readout_probe`):
for each ``--text-encoder``, a linear colour readout of the standardised, mean-pooled features fitted
on the pick tasks' training phrasings (and once more with the training-only synonym rewrites added),
scored on each held-out phrasing and on unseen colour words in a training phrasing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from crl.envs.tasks import COLOR_SYNONYMS, COLOR_TRAIN_SYNONYMS, COLORS, color_tasks, get_suite, get_task  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules.config import PolicyConfig  # noqa: E402
from crl.modules.language import masked_mean  # noqa: E402
from crl.modules.vla import CompressorVLA  # noqa: E402
from crl.modules.text import KNOWN_TEXT_ENCODERS  # noqa: E402
from crl.pipeline import resolve_policy_dir  # noqa: E402


def pooled(model: CompressorVLA, texts: list[str], raw: bool = False) -> torch.Tensor:
    """``L_pooled`` (B, D) of ``texts``; ``raw``: the text encoder's features before its projector."""
    ids, mask = model.instructions(texts)
    with torch.no_grad():
        if raw:
            return masked_mean(model.text_encoder.features(ids, mask), mask)
        return model.pooled_instruction(ids, mask)


def score(vectors_train: torch.Tensor, train_tasks: list[int], vectors_held: torch.Tensor, held_tasks: list[int]) -> dict:
    """Nearest-task accuracy and mean margin of held-out vectors against the training ones."""
    sim = torch.nn.functional.normalize(vectors_held, dim=-1) @ torch.nn.functional.normalize(vectors_train, dim=-1).T  # (H, T)
    train_tasks_t, held_tasks_t = torch.tensor(train_tasks), torch.tensor(held_tasks)
    own = held_tasks_t[:, None] == train_tasks_t[None, :]  # (H, T)
    nearest = train_tasks_t[sim.argmax(-1)]
    best_own = sim.masked_fill(~own, -2).max(-1).values
    best_other = sim.masked_fill(own, -2).max(-1).values
    return {"nearest_task_accuracy": float((nearest == held_tasks_t).float().mean()),
            "margin": float((best_own - best_other).mean()),
            "per_paraphrase_correct": (nearest == held_tasks_t).tolist()}


def separation(model: CompressorVLA, train: list[tuple[int, str]], vectors: torch.Tensor, raw: bool = False) -> dict:
    """How far apart the tasks' instruction vectors are, and at what scale the tokens enter the LLM.

    ``cos_across_tasks``: mean cosine of ``L_pooled`` between training phrasings of different tasks (near
    1: the instructions are one vector to the compressor, whatever the colour word). ``token_scale``: the
    instruction tokens' mean norm over the mean norm of the LLM's input embedding rows (the BOS token's
    neighbours in the sequence; 1 is the scale of the others; None for raw features, which are not in the
    LLM's width). ``vectors``: the training phrasings' ``pooled(model, ..., raw)``, as :func:`score` takes them."""
    texts, task = [t for _, t in train], torch.tensor([i for i, _ in train])
    vectors = torch.nn.functional.normalize(vectors, dim=-1)
    other = task[:, None] != task[None, :]
    cos = float((vectors @ vectors.T)[other].mean())
    if raw:
        return {"cos_across_tasks": cos, "token_scale": None}
    ids, mask = model.instructions(texts)
    with torch.no_grad():
        norms = model.embed_instruction(ids, mask).norm(dim=-1)[mask.bool()]
        rows = model.language_model.get_input_embeddings().weight.norm(dim=-1)
    return {"cos_across_tasks": cos, "token_scale": float(norms.mean() / rows.mean())}


def readout_probe(model: CompressorVLA, names: list[str], steps: int = 2000, lr: float = 0.05, synonyms: bool = False) -> dict:
    """Does a colour readout fitted on the training phrasings carry over to held-out words?

    The policy has to learn which cube a phrasing names from the training phrasings alone; the simplest such
    learner is a linear readout of ``L_pooled``'s input (the standardised features, mean-pooled), fitted here
    by full-batch gradient descent on cross-entropy from zero (deterministic), as the trainer would fit it.
    Scored on each kind of held-out phrasing (one per task) and on the first training phrasing with an
    unseen colour word: the held-out synonym (``COLOR_SYNONYMS``) and each training-only one
    (``COLOR_TRAIN_SYNONYMS``, never trained on here). ``names``: colour-suite tasks naming one colour each
    (the pick tasks). ``synonyms``: the fit also sees every training phrasing with each training-only synonym
    (what ``curriculum.synonym_share`` adds), and is then scored on the held-out words only. Chance 1 / len(names)."""
    encoder, tasks = model.text_encoder, [get_task(name) for name in names]
    colours = [color_tasks()[name][0] for name in names]
    train = [(i, text) for i, t in enumerate(tasks) for text in t.phrasings("train")]
    if synonyms:
        train += [(i, text.replace(colours[i], w)) for i, text in list(train) for w in COLOR_TRAIN_SYNONYMS[colours[i]]]
    model.fit_instruction_standardisation([text for _, text in train])

    def features(texts: list[str]) -> torch.Tensor:
        ids, mask = model.instructions(texts)
        with torch.no_grad():
            return masked_mean(encoder.standardised(ids, mask), mask)

    x, y = features([text for _, text in train]), torch.tensor([i for i, _ in train])
    weight = torch.zeros(x.shape[1], len(tasks), requires_grad=True)
    optimiser = torch.optim.SGD([weight], lr=lr)
    for _ in range(steps):
        loss = torch.nn.functional.cross_entropy(x @ weight, y)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    def correct(rows: list[tuple[int, str]]) -> list[bool]:
        with torch.no_grad():
            return ((features([text for _, text in rows]) @ weight).argmax(-1) == torch.tensor([i for i, _ in rows])).tolist()

    first = [t.phrasings("train")[0] for t in tasks]
    sets = {f"held-out phrasing {k + 1}": [(i, t.phrasings("heldout")[k]) for i, t in enumerate(tasks)]
            for k in range(len(tasks[0].phrasings("heldout")))}
    sets["held-out synonym in a training phrasing"] = [(i, first[i].replace(c, COLOR_SYNONYMS[c])) for i, c in enumerate(colours)]
    if not synonyms:
        sets["training-only synonym in a training phrasing"] = [(i, first[i].replace(c, w)) for i, c in enumerate(colours)
                                                                 for w in COLOR_TRAIN_SYNONYMS[c]]
    results = {name: correct(rows) for name, rows in sets.items()}
    return {"final_loss": loss.item(), "texts": {name: [text for _, text in rows] for name, rows in sets.items()},
            "correct": results, "accuracy": {name: sum(r) / len(r) for name, r in results.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="ColorSuite")
    parser.add_argument("--checkpoint", type=Path, nargs="*", default=[], help="trained runs or policy directories")
    parser.add_argument("--text-encoder", nargs="+", default=["all-minilm-l6-v2"],
                        help=f"one or more: {', '.join(KNOWN_TEXT_ENCODERS)}, or a model directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/instruction_embeddings.json"))
    args = parser.parse_args()

    tasks = [get_task(name) for name in get_suite(args.suite)]
    train = [(i, text) for i, t in enumerate(tasks) for text in t.phrasings("train")]
    held = [(i, text) for i, t in enumerate(tasks) for text in t.phrasings("heldout")]
    if not held:
        raise ValueError(f"suite {args.suite} has no held-out paraphrases (TaskSpec.heldout_instructions)")

    torch.manual_seed(args.seed)
    encoders: dict[str, tuple[CompressorVLA, bool]] = {"llm_embeddings (random init)": (CompressorVLA(PolicyConfig()), False)}
    colour_rows = []
    pick_tasks = [f"Pick{c.title()}Cube" for c in COLORS]  # the suite's pick tasks, one colour each
    for name in args.text_encoder:
        text_model = CompressorVLA(PolicyConfig(text_encoder={"pretrained": name}))
        encoders[f"{name} (raw mean-pooled)"] = (text_model, True)
        encoders[f"{name} (random projector)"] = (text_model, False)
        fitted = CompressorVLA(PolicyConfig(text_encoder={"pretrained": name}))
        fitted.fit_instruction_standardisation([t for _, t in train])  # what the trainer does with a dataset's instructions
        encoders[f"{name} (standardised, projector at init)"] = (fitted, False)
        picks = CompressorVLA(PolicyConfig(text_encoder={"pretrained": name}))  # standardised on the pick tasks' phrasings
        colour_rows.append({"encoder": name, "fit": "training phrasings", **readout_probe(picks, pick_tasks)})
        colour_rows.append({"encoder": name, "fit": "+ training-only synonyms",
                            **readout_probe(picks, pick_tasks, synonyms=True)})
    for path in args.checkpoint:
        encoders[f"trained: {path}"] = (CompressorVLA.from_pretrained(resolve_policy_dir(path)), False)

    rows = []
    for name, (model, raw) in encoders.items():
        vectors_train = pooled(model, [t for _, t in train], raw)
        result = score(vectors_train, [i for i, _ in train], pooled(model, [t for _, t in held], raw), [i for i, _ in held])
        rows.append({"encoder": name, **result, **separation(model, train, vectors_train, raw)})

    print(f"\n{args.suite}: {len(held)} held-out paraphrases of {len(tasks)} tasks against {len(train)} training phrasings "
          f"(chance {1 / len(tasks):.0%})")
    print(f"{'encoder':<60} {'nearest task':>12} {'margin':>7} {'cos across tasks':>16} {'token scale':>11}")
    for r in rows:
        scale = "-" if r["token_scale"] is None else f"{r['token_scale']:.2f}"
        print(f"{r['encoder']:<60} {r['nearest_task_accuracy']:12.0%} {r['margin']:7.3f} {r['cos_across_tasks']:16.3f} {scale:>11}")
    missed = {r["encoder"]: [held[j][1] for j, ok in enumerate(r["per_paraphrase_correct"]) if not ok] for r in rows}

    print(f"\ncolour readout fitted on the pick tasks' training phrasings, top-1 on unseen phrasings (chance {1 / len(pick_tasks):.0%})")
    for r in colour_rows:
        print(f"  {r['encoder']}, fitted on the {r['fit']} (fit loss {r['final_loss']:.3f})")
        for name in r["accuracy"]:
            wrong = [t for t, ok in zip(r["texts"][name], r["correct"][name]) if not ok]
            print(f"    {name:<46} {r['accuracy'][name]:5.0%}" + (f"  missed: {'; '.join(wrong)}" if wrong else ""))
    write_text_atomic(args.output, json.dumps({"suite": args.suite, "heldout": [t for _, t in held], "rows": rows,
                                               "missed": missed, "colour_words": colour_rows}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
