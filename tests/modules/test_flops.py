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
