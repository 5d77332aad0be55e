"""FLOPs of the paper-scale Compressor-VLA variants, beside the paper's figures (Tables 2 and 3).

    python scripts/flops.py output=flops.json [text_tokens=20] [model=openvla_oft_7b]

Builds each variant on the meta device (DINOv2-L + SigLIP-so400m at 224 px, LLaMA-2-7B, 2
images, chunk 8, 7-D actions, proprio), counts one forward pass with torch.utils.flop_counter
and writes rows {variant, k, w, tokens, tflops, ratio_to_none, ...}. Units: tera-MACs, as thop
(the paper's counter) reports them; see the "unit" and "notes" fields of the output.
"""

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig

from crl.io import write_text_atomic
from crl.modules.factory import load_config_group, policy_config
from crl.modules.flops import count_macs

# (variant, k, w, paper TFLOPs, paper tokens)
ROWS = [
    ("none", 16, 2, 3.95, 512),
    ("stc_src", 8, 2, 1.51, 144),
    ("stc_src", 16, 2, 1.62, 160),
    ("stc_src", 32, 2, 1.83, 192),
    ("stc_src", 16, 4, 0.86, 64),
    ("stc_src", 16, 8, 0.70, 40),
    ("stc_only", 16, 2, 0.76, 32),
    ("src_only", 16, 2, 1.20, 128),
    ("no_guidance", 16, 2, 1.43, 160),
    ("stc_src_film", 16, 2, 1.62, 160),
]


def unit(none: dict) -> str:
    return (
        "tera-MACs (multiply-accumulates = FLOPs / 2), the convention of thop, which the paper uses. "
        "'tflops' counts everything after the vision encoder (compressor or projector, LLM, heads): the "
        f"paper's uncompressed figure, {none['paper_tflops']}, matches that (here {none['tflops']:.2f}) and not "
        f"the total with the two ViTs ({none['tflops_with_vision']:.2f}, in 'tflops_with_vision'); the encoder "
        f"costs the same {none['tflops_with_vision'] - none['tflops']:.2f} T in every variant."
    )


def explain(row: dict, per_token: float, reference: dict) -> str:
    """Why a row differs from the paper, from the measured cost of one LLM token."""
    gap = row["tflops"] - row["paper_tflops"]
    if abs(gap) <= 0.05 * row["paper_tflops"]:
        return "within 5% of the paper"
    expected = reference["paper_tflops"] + (row["tokens"] - reference["tokens"]) * per_token
    text = (
        f"{gap:+.2f} T from the paper. Each visual token costs {per_token * 1e3:.1f} GMACs in the 7B LLM, so from the "
        f"paper's own stc_src figure ({reference['paper_tflops']}) {row['tokens']} tokens predict {expected:.2f} T; "
    )
    if row["tokens"] == reference["tokens"]:
        text += (
            "this variant has the same token count as stc_src, and its compressor differs by a few GMACs "
            f"({row['compressor_tflops'] * 1e3:.1f} G here), so the paper's lower figure is not explained by the architecture it describes"
        )
    else:
        text += "the paper's figure is lower than its own per-token cost implies (its counter or prompt length may differ for this row)"
    return text


@hydra.main(config_path="../configs", config_name="flops", version_base="1.3")
def main(cfg: DictConfig) -> None:
    rows = []
    for variant, k, w, paper, paper_tokens in ROWS:
        compressor = {**load_config_group("compressor", variant), "k": k, "w": w}
        config = policy_config(cfg.model, compressor)
        macs = count_macs(config, text_tokens=cfg.text_tokens)
        after_vision = macs["total"] - macs["vision"]
        rows.append(
            {
                "variant": variant,
                "k": k,
                "w": w,
                "tokens": config.visual_tokens,
                "paper_tokens": paper_tokens,
                "llm_sequence": macs["llm_tokens"],
                "tflops": after_vision / 1e12,
                "tflops_with_vision": macs["total"] / 1e12,
                "llm_tflops": macs["llm"] / 1e12,
                "compressor_tflops": (macs["compressor"] + macs["projector"]) / 1e12,
                "paper_tflops": paper,
            }
        )
    none = rows[0]
    reference = next(r for r in rows if r["variant"] == "stc_src" and r["k"] == 16 and r["w"] == 2)
    per_token = (none["llm_tflops"] - reference["llm_tflops"]) / (none["tokens"] - reference["tokens"])
    for row in rows:
        row["ratio_to_none"] = row["tflops"] / none["tflops"]
        row["paper_ratio_to_none"] = row["paper_tflops"] / none["paper_tflops"]
        row["note"] = explain(row, per_token, reference)

    print(f"{'variant':>13} {'k':>3} {'w':>2} {'tokens':>6} {'paper':>5} {'TMACs':>6} {'paper':>6} {'ratio':>6} {'paper':>6}  note")
    for r in rows:
        print(
            f"{r['variant']:>13} {r['k']:>3} {r['w']:>2} {r['tokens']:>6} {r['paper_tokens']:>5} {r['tflops']:6.2f} "
            f"{r['paper_tflops']:6.2f} {r['ratio_to_none']:6.3f} {r['paper_ratio_to_none']:6.3f}  {r['note']}"
        )
    print(f"\nunit: {unit(none)}")
    output = Path(hydra.utils.to_absolute_path(cfg.output))
    write_text_atomic(output, json.dumps({"unit": unit(none), "text_tokens": cfg.text_tokens, "rows": rows}, indent=2))
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
