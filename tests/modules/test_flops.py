"""FLOPs counting at paper scale on the meta device (no weights are allocated)."""

import pytest

from crl.modules.factory import load_config_group, policy_config
from crl.modules.flops import count_macs


@pytest.fixture(scope="module")
def paper():
    return {v: count_macs(policy_config(load_config_group("model", "openvla_oft_7b"), load_config_group("compressor", v)))
            for v in ("none", "stc_src")}


class TestCountMacs:
    def test_sequence_lengths(self, paper):
        # BOS + visual tokens + proprio + 20 text tokens + 8 x 7 action placeholders
        assert paper["none"]["llm_tokens"] == 1 + 512 + 1 + 20 + 56
        assert paper["stc_src"]["llm_tokens"] == 1 + 160 + 1 + 20 + 56

    def test_llm_matches_a_7b_llama(self, paper):
        # 2 x 6.6e9 MACs per token in the linear layers is the size of LLaMA-2-7B; 590 tokens -> ~3.9 T
        assert 3.85e12 < paper["none"]["llm"] < 4.0e12

    def test_ratio_near_the_paper(self, paper):
        after_vision = {v: m["total"] - m["vision"] for v, m in paper.items()}
        ratio = after_vision["stc_src"] / after_vision["none"]
        assert abs(ratio / 0.41 - 1) < 0.10, ratio
        assert paper["none"]["vision"] == paper["stc_src"]["vision"] > 0.3e12  # two ViTs on two images


def readme_flops_rows() -> list[dict]:
    """The rows of the "FLOPs at paper scale" table of ``docs/policy.md``: variant, k, w, tokens, TMACs, ratio."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "policy.md").read_text()
    section = text[text.index("## FLOPs at paper scale"):]
    rows = []
    for line in section.splitlines():
        cells = [c.strip().strip("*") for c in line.strip().strip("|").split("|")]
        if len(cells) == 8 and cells[1].isdigit():
            rows.append({"variant": cells[0], "k": int(cells[1]), "w": int(cells[2]), "tokens": int(cells[3]),
                         "tmacs": float(cells[4]), "ratio": float(cells[6])})
        elif rows and not line.startswith("|"):
            break
    return rows


class TestReadmeTable:
    @pytest.mark.slow  # 50 s: ten 7B models on the meta device; TestCountMacs checks the counter in the fast tier
    def test_every_row_is_what_the_counter_gives(self):
        """The README's table, row by row, against count_macs now (after the vision encoder, as printed)."""
        rows = readme_flops_rows()
        assert len(rows) == 10
        model = load_config_group("model", "openvla_oft_7b")
        baseline = None
        for row in rows:
            config = policy_config(model, {**load_config_group("compressor", row["variant"]), "k": row["k"], "w": row["w"]})
            macs = count_macs(config)
            after_vision = (macs["total"] - macs["vision"]) / 1e12
            baseline = baseline or after_vision  # the first row is `none`
            assert config.visual_tokens == row["tokens"], row
            assert round(after_vision, 2) == row["tmacs"], (row, after_vision)
            assert round(after_vision / baseline, 3) == row["ratio"], (row, after_vision / baseline)
