"""STC, SRC and their composition, on their own."""

import pytest
import torch

from crl.modules import CompressorConfig, FiLM, MLPProjector, SemanticTaskCompressor, SpatialRefinementCompressor, TokenCompressor

D, LANG, GRID = 32, 24, (8, 8)


def visual(batch=2):
    return torch.randn(batch, GRID[0] * GRID[1], D)


class TestFiLM:
    def test_identity_at_init(self):
        film = FiLM(LANG, D, 4)
        x = torch.randn(2, 4, D)
        assert torch.equal(film(x, torch.randn(2, LANG)), x)

    def test_modulates_once_trained(self):
        film = FiLM(LANG, D, 4)
        torch.nn.init.normal_(film.mlp[-1].weight, std=0.1)
        x = torch.randn(2, 4, D)
        assert not torch.allclose(film(x, torch.randn(2, LANG)), x)


class TestSemanticTaskCompressor:
    def test_shapes(self):
        stc = SemanticTaskCompressor(D, LANG, num_queries=5, num_heads=4)
        z, w = stc(visual(), torch.randn(2, LANG), need_weights=True)
        assert z.shape == (2, 5, D) and w.shape == (2, 5, 64)
        assert torch.allclose(w.sum(-1), torch.ones(2, 5))  # a distribution over all N tokens

    def test_guided_needs_language(self):
        with pytest.raises(ValueError, match="pooled instruction"):
            SemanticTaskCompressor(D, LANG)(visual(), None)

    def test_unguided_ignores_language(self):
        stc = SemanticTaskCompressor(D, LANG, guided=False)
        x = visual()
        assert torch.equal(stc(x, torch.randn(2, LANG))[0], stc(x, None)[0])

    def test_bad_heads(self):
        with pytest.raises(ValueError, match="num_heads=5 must divide the token width 32"):
            SemanticTaskCompressor(D, LANG, num_heads=5)


class TestSpatialRefinementCompressor:
    @pytest.mark.parametrize("w", [1, 2, 4, 8])
    def test_shapes(self, w):
        src = SpatialRefinementCompressor(D, LANG, window=w, num_heads=4)
        z, att = src(visual(), GRID, torch.randn(2, LANG), need_weights=True)
        assert z.shape == (2, (8 // w) ** 2, D) and att.shape == (2, (8 // w) ** 2, w * w)

    def test_attends_only_within_window(self):
        src = SpatialRefinementCompressor(D, LANG, window=2, num_heads=4, guidance=None)
        x = visual(1)
        z0, _ = src(x, GRID, None)
        x2 = x.clone()
        x2[0, 63] += 10.0  # the last token: in the last window only (row-major windows)
        z1, _ = src(x2, GRID, None)
        changed = (z0 - z1).abs().amax(-1)[0] > 1e-6
        assert changed.tolist() == [False] * 15 + [True]

    def test_window_must_divide_grid(self):
        src = SpatialRefinementCompressor(D, LANG, window=3, num_heads=4)
        with pytest.raises(ValueError, match="window size w=3 must divide the patch grid 8x8"):
            src(visual(), GRID, torch.randn(2, LANG))

    def test_a_zero_hint_starts_unguided_and_learns(self):
        torch.manual_seed(0)
        x, grid = visual(), GRID
        src = SpatialRefinementCompressor(D, LANG, window=2, num_heads=4, hint_init="zero")
        red, blue = torch.randn(2, LANG), torch.randn(2, LANG)
        assert torch.equal(src(x, grid, red)[0], src(x, grid, blue)[0])  # q = q_raw: the words change nothing yet
        torch.manual_seed(0)
        default = SpatialRefinementCompressor(D, LANG, window=2, num_heads=4)
        assert not torch.allclose(default(x, grid, red)[0], default(x, grid, blue)[0])  # the default init's hint does
        src(x, grid, red)[0].pow(2).sum().backward()
        assert src.lang_mlp[-1].weight.grad.abs().sum() > 0  # the hint's first gradient is not zero

    def test_zero_hint_init_needs_additive_guidance(self):
        with pytest.raises(ValueError, match="hint_init='zero'.*guidance='film'"):
            SpatialRefinementCompressor(D, LANG, guidance="film", hint_init="zero")
        with pytest.raises(ValueError, match="hint_init='small'"):
            SpatialRefinementCompressor(D, LANG, hint_init="small")
        with pytest.raises(ValueError, match="compressor.hint_init='small'"):
            CompressorConfig(hint_init="small")

    @pytest.mark.parametrize("variant", ["stc_src", "src_only"])
    def test_the_config_reaches_the_variants_src(self, variant):
        module = CompressorConfig(variant=variant, hint_init="zero").spec.build(D, LANG, CompressorConfig(variant=variant, hint_init="zero"))
        assert not module.src.lang_mlp[-1].weight.any()
        module = CompressorConfig(variant=variant).spec.build(D, LANG, CompressorConfig(variant=variant))
        assert module.src.lang_mlp[-1].weight.any()

    def test_bad_guidance(self):
        with pytest.raises(ValueError, match="guidance='concat'"):
            SpatialRefinementCompressor(D, LANG, guidance="concat")


class TestQueryNorm:
    @staticmethod
    def entropy(weights):
        return -(weights * weights.clamp_min(1e-12).log()).sum(-1).mean().item()

    def test_normalised_queries_make_the_initial_attention_depend_on_the_tokens(self):
        x = visual(4) * 3  # distinct tokens: attention can tell them apart
        torch.manual_seed(0)
        plain = SemanticTaskCompressor(D, LANG, num_queries=4, num_heads=4)
        torch.manual_seed(0)
        normed = SemanticTaskCompressor(D, LANG, num_queries=4, num_heads=4, query_norm=True)
        lang = torch.randn(4, LANG)
        uniform = torch.log(torch.tensor(float(x.shape[1]))).item()
        h_plain, h_normed = self.entropy(plain(x, lang, True)[1]), self.entropy(normed(x, lang, True)[1])
        # the unnormalised queries' scale (~D^-1/2 per entry) leaves the maps all but uniform; unit-scale
        # queries move them an order of magnitude further from it (still soft: the projections are small too)
        assert uniform - h_normed > 10 * (uniform - h_plain), (h_plain, h_normed, uniform)

    def test_off_by_default_and_saved_policies_keep_their_weights(self):
        for module in (SemanticTaskCompressor(D, LANG), SpatialRefinementCompressor(D, LANG)):
            assert not any("norm_q" in name for name in module.state_dict())  # an old checkpoint loads unchanged
        src = SpatialRefinementCompressor(D, LANG, num_heads=4, query_norm=True)
        assert {"norm_q.weight", "norm_q.bias"} <= set(src.state_dict())
        for variant in ("stc_src", "no_guidance", "src_only"):
            cfg = CompressorConfig(variant=variant, query_norm=True)
            assert isinstance(cfg.spec.build(D, LANG, cfg).src.norm_q, torch.nn.LayerNorm)


class TestTokenCompressor:
    def test_concat_counts(self):
        comp = TokenCompressor(SemanticTaskCompressor(D, LANG, 16, 4), SpatialRefinementCompressor(D, LANG, 2, 4))
        out = comp(visual(), GRID, torch.randn(2, LANG), need_weights=True)
        assert out.tokens.shape == (2, 16 + 16, D) == (2, comp.num_tokens(GRID), D)
        assert out.stc_attention.shape == (2, 16, 64) and out.src_attention.shape == (2, 16, 4)

    def test_needs_a_path(self):
        with pytest.raises(ValueError, match="at least one"):
            TokenCompressor(None, None)

    def test_projector_keeps_every_token(self):
        assert MLPProjector(D, 48)(visual(), GRID).tokens.shape == (2, 64, 48)


class TestCompressorConfig:
    # the paper's token counts: 2 images of a 16x16 patch grid (224 px, patch 14)
    @pytest.mark.parametrize(
        "variant,k,w,tokens",
        [
            ("stc_src", 16, 2, 160), ("stc_src", 8, 2, 144), ("stc_src", 32, 2, 192),
            ("stc_src", 16, 4, 64), ("stc_src", 16, 8, 40), ("stc_only", 16, 2, 32),
            ("src_only", 16, 2, 128), ("none", 16, 2, 512), ("no_guidance", 16, 2, 160), ("stc_src_film", 16, 2, 160),
        ],
    )
    def test_paper_token_counts(self, variant, k, w, tokens):
        assert 2 * CompressorConfig(variant=variant, k=k, w=w).tokens_per_image((16, 16)) == tokens

    def test_unknown_variant(self):
        with pytest.raises(ValueError, match="unknown compressor variant 'stc'"):
            CompressorConfig(variant="stc")

    def test_w_must_divide(self):
        with pytest.raises(ValueError, match="compressor.w=3: the window size must divide the patch grid 16x16"):
            CompressorConfig(w=3).tokens_per_image((16, 16))
