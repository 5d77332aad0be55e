"""The whole Compressor-VLA policy as TensorDict modules: real transformers models at tiny sizes."""

import pytest
import torch
from tensordict import TensorDict

from crl import keys
from crl.modules import VARIANTS, CompressorVLAPolicy, PolicyConfig
from crl.modules.vla import CompressorVLA

PICK, PUSH = "pick up the red cube and move it to the goal", "push the blue cube to the red and white target"


def config(variant="stc_src", **kw):
    kw.setdefault("proprio_dim", 5)
    kw.setdefault("compressor", {"variant": variant, "num_heads": 4})
    return PolicyConfig(action_dim=4, chunk_size=4, **kw)


def batch(n=3, size=64, instruction=PICK, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": {
                "image": {"base_camera": torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=g)},
                "state": torch.randn(n, 5, generator=g),
            },
            "language_instruction": instruction,
        },
        batch_size=[n],
    )


def trained_film(policy):
    """FiLM starts as the identity (zero last layer); give it the weights a few updates would."""
    for module in policy.modules():
        if type(module).__name__ == "FiLM":
            torch.nn.init.normal_(module.mlp[-1].weight, std=0.05)
    return policy


class TestCompressorVLAPolicy:
    @pytest.mark.parametrize("variant", sorted(VARIANTS))
    def test_shapes_and_token_counts(self, variant):
        policy = CompressorVLAPolicy(config(variant))
        out = policy(batch())
        expected = {"stc_src": 16 + 16, "stc_src_film": 32, "no_guidance": 32, "stc_only": 16, "src_only": 16, "none": 64}
        assert out[keys.VISUAL_TOKENS_KEY].shape == (3, expected[variant], 128) == (3, policy.config.visual_tokens, 128)
        assert out[keys.ACTION_CHUNK_KEY].shape == (3, 4, 4)
        assert torch.equal(out[keys.ACTION_KEY], out[keys.ACTION_CHUNK_KEY][:, 0])

    def test_a_new_variant_is_one_registry_entry(self, tmp_path):
        """A contributor's variant: registered once, it builds, counts its tokens, returns its attention
        maps, and saves and reloads; bad registrations are refused."""
        from crl.modules.compressor import SemanticTaskCompressor, TokenCompressor
        from crl.modules.variants import register_variant

        register_variant("stc_unguided_only", attention=("stc",), description="STC without the instruction, no SRC",
                         build=lambda dim, lang, c: TokenCompressor(SemanticTaskCompressor(dim, lang, c.k, c.num_heads, False), None),
                         tokens=lambda grid, c: c.k)
        try:
            policy = CompressorVLAPolicy(config("stc_unguided_only", compressor={"variant": "stc_unguided_only", "k": 6,
                                                                                  "num_heads": 4}), return_attention=True)
            out = policy(batch())
            assert out[keys.VISUAL_TOKENS_KEY].shape == (3, 6, 128) and policy.config.visual_tokens == 6
            assert keys.STC_ATTENTION_KEY in out.keys(True) and keys.SRC_ATTENTION_KEY not in out.keys(True)
            a = policy.encoder(batch(instruction=PICK))[keys.VISUAL_TOKENS_KEY]
            b = policy.encoder(batch(instruction=PUSH))[keys.VISUAL_TOKENS_KEY]
            assert torch.allclose(a, b)  # unguided, as registered
            again = CompressorVLAPolicy.from_pretrained(policy.save_pretrained(tmp_path / "p"))
            assert again.config.compressor.variant == "stc_unguided_only"
            with pytest.raises(ValueError, match="'stc_unguided_only' is already registered"):
                register_variant("stc_unguided_only", build=None, tokens=None)
        finally:
            VARIANTS.pop("stc_unguided_only")
        with pytest.raises(ValueError, match="attention=\\['xyz'\\] names \\['xyz'\\]"):
            register_variant("bad", build=None, tokens=None, attention=("xyz",))
        with pytest.raises(ValueError, match="unknown compressor variant 'stc_unguided_only'; expected one of"):
            config("stc_unguided_only")

    def test_two_cameras_concatenate(self):
        policy = CompressorVLAPolicy(config(cameras=["base_camera", "hand_camera"]))
        td = batch()
        td["observation", "image", "hand_camera"] = td["observation", "image", "base_camera"].flip(-1)
        assert policy(td)[keys.VISUAL_TOKENS_KEY].shape == (3, 64, 128)

    @pytest.mark.parametrize("variant", ["stc_src", "stc_src_film", "stc_only", "src_only", "no_guidance", "none"])
    def test_instruction_guidance(self, variant):
        policy = trained_film(CompressorVLAPolicy(config(variant))).eval()
        a = policy.encoder(batch(instruction=PICK))[keys.VISUAL_TOKENS_KEY]
        b = policy.encoder(batch(instruction=PUSH))[keys.VISUAL_TOKENS_KEY]
        guided = variant not in ("no_guidance", "none")
        assert (not torch.allclose(a, b, atol=1e-6)) == guided

    def test_any_batch_shape(self):
        policy = CompressorVLAPolicy(config()).eval()
        td = batch(6)
        flat = policy(td.clone())[keys.ACTION_CHUNK_KEY]
        nested = policy(td.clone().reshape(2, 3))[keys.ACTION_CHUNK_KEY]
        single = policy(td[0].clone())[keys.ACTION_CHUNK_KEY]
        assert nested.shape == (2, 3, 4, 4) and single.shape == (4, 4)
        torch.testing.assert_close(nested.reshape(6, 4, 4), flat)
        torch.testing.assert_close(single, flat[0], atol=1e-5, rtol=1e-4)

    def test_attention_maps(self):
        policy = CompressorVLAPolicy(config(), return_attention=True)
        out = policy(batch())
        assert out[keys.STC_ATTENTION_KEY].shape == (3, 1, 16, 64)  # (B, cameras, k, N)
        assert out[keys.SRC_ATTENTION_KEY].shape == (3, 1, 16, 4)  # (B, cameras, windows, w*w)

    def test_gradients_reach_every_trainable_parameter(self):
        policy = CompressorVLAPolicy(config())
        opt = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=1e-3)
        td = batch()
        for _ in range(3):  # after one update the zero-initialised FiLM layers pass gradient on
            opt.zero_grad()
            policy(td.clone())[keys.ACTION_CHUNK_NORMALIZED_KEY].abs().mean().backward()
            opt.step()
        named = dict(policy.model.named_parameters())
        no_grad = [n for n, p in named.items() if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)]
        assert not no_grad
        assert all(p.requires_grad for p in named.values())  # random weights: everything trains

    @pytest.mark.parametrize("variant", ["stc_src", "none"])
    def test_each_half_owns_what_it_runs(self, variant):
        """The decoder's parameters are what trains from stored tokens: every one gets a gradient from a
        decoder-only loss, none of the vision tower's or compressor's is among them."""
        policy = CompressorVLAPolicy(config(variant))
        model = policy.model
        encoder, decoder = set(policy.encoder.parameters()), set(policy.decoder.parameters())
        assert encoder | decoder == set(model.parameters())
        shared = {id(p) for p in model.language_model.get_input_embeddings().parameters()}
        assert {id(p) for p in encoder & decoder} == shared  # only the instruction embeddings (L_pooled and the text)
        vision = set(model.vision_tower.parameters()) | set(model.multi_modal_projector.parameters())
        vision |= set(model.compressor.parameters()) if model.compressor is not None else set()
        assert not vision & decoder and vision <= encoder

        with torch.no_grad():
            tokens = policy.encoder(batch())
        policy.decoder(tokens)[keys.ACTION_CHUNK_NORMALIZED_KEY].abs().mean().backward()
        no_grad = [n for n, p in policy.decoder.named_parameters() if p.grad is None]
        assert not no_grad
        assert all(p.grad is None for p in vision)

    def test_overfits_a_fixed_batch(self):
        torch.manual_seed(0)
        policy = CompressorVLAPolicy(config())
        td = batch(8)
        target = torch.randn(8, 4, 4)
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
        losses = []
        for _ in range(150):
            opt.zero_grad()
            loss = (policy(td.clone())[keys.ACTION_CHUNK_NORMALIZED_KEY] - target).abs().mean()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert losses[-1] < 0.2 * losses[0], losses[::25]

    def test_normalisation_travels_with_the_model(self, tmp_path):
        policy = CompressorVLAPolicy(config()).eval()
        policy.model.set_normalization(action_mean=torch.full((4,), 2.0), action_std=torch.full((4,), 3.0),
                                       state_mean=torch.full((5,), 1.0), state_std=torch.full((5,), 4.0))
        out = policy(batch())
        torch.testing.assert_close(out[keys.ACTION_CHUNK_KEY], out[keys.ACTION_CHUNK_NORMALIZED_KEY] * 3 + 2)
        loaded = CompressorVLAPolicy.from_pretrained(policy.save_pretrained(tmp_path / "policy")).eval()
        torch.testing.assert_close(loaded.model.action_std, torch.full((4,), 3.0))
        torch.testing.assert_close(loaded.model.state_mean, torch.full((5,), 1.0))
        torch.testing.assert_close(loaded(batch())[keys.ACTION_CHUNK_KEY], out[keys.ACTION_CHUNK_KEY])
        with pytest.raises(ValueError, match=r"action_std has shape \(3,\); expected \(4,\)"):
            policy.model.set_normalization(action_std=torch.ones(3))
        with pytest.raises(ValueError, match="state_std holds non-finite values"):
            policy.model.set_normalization(state_std=torch.full((5,), float("nan")))

    def test_one_row_statistics_are_finite(self):
        from crl.data.dataset import statistics

        stats = statistics("state", torch.tensor([[1.0, 2.0]]))
        assert stats["state_std"].tolist() == [0.0, 0.0] and stats["state_mean"].tolist() == [1.0, 2.0]
        policy = CompressorVLAPolicy(config(proprio_dim=2))
        policy.model.set_normalization(**stats)  # floored to 1e-6: a finite normalised state
        assert torch.isfinite(policy.model.normalise_state(torch.tensor([[1.0, 2.5]]))).all()

    def test_save_load_round_trip(self, tmp_path):
        policy = trained_film(CompressorVLAPolicy(config(), return_attention=True)).eval()
        policy.model.set_normalization(state_mean=torch.arange(5.0), action_std=torch.full((4,), 0.5))
        before = policy(batch())
        policy.save_pretrained(tmp_path / "ckpt")
        policy.save_pretrained(tmp_path / "ckpt")  # overwriting an existing save is atomic too
        assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["config.json", "model.safetensors", "tokenizer"]
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no staging leftovers
        loaded = CompressorVLAPolicy.from_pretrained(tmp_path / "ckpt", return_attention=True).eval()
        after = loaded(batch())
        for key in (keys.VISUAL_TOKENS_KEY, keys.ACTION_CHUNK_KEY, keys.STC_ATTENTION_KEY):
            assert torch.equal(before[key], after[key]), key


    def test_sharded_weights_load_whole_in_one_process(self, tmp_path):
        """What train.checkpoint_format=sharded writes (DCP shards in model.dcp/, no safetensors) loads as
        any policy, with no process group; a shard set of another architecture is refused by name."""
        import torch.distributed.checkpoint as dcp

        policy = trained_film(CompressorVLAPolicy(config())).eval()
        before = policy(batch())
        policy.model.save_pretrained(tmp_path / "ckpt", weights=False)
        dcp.save(policy.model.state_dict(), checkpoint_id=str(tmp_path / "ckpt" / "model.dcp"), no_dist=True)
        assert not (tmp_path / "ckpt" / "model.safetensors").exists()
        loaded = CompressorVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
        assert torch.equal(before[keys.ACTION_CHUNK_KEY], loaded(batch())[keys.ACTION_CHUNK_KEY])
        untrained = CompressorVLAPolicy(CompressorVLA.from_pretrained(tmp_path / "ckpt", load_weights=False)).eval()
        assert not torch.equal(before[keys.ACTION_CHUNK_KEY], untrained(batch())[keys.ACTION_CHUNK_KEY])

        other = CompressorVLAPolicy(config("stc_only")).model
        other.save_pretrained(tmp_path / "other", weights=False)
        dcp.save(policy.model.state_dict(), checkpoint_id=str(tmp_path / "other" / "model.dcp"), no_dist=True)
        with pytest.raises(ValueError, match="other/model.dcp does not hold the weights config.json describes"):
            CompressorVLA.from_pretrained(tmp_path / "other")


class TestBadInput:
    def test_wrong_image_size(self):
        with pytest.raises(ValueError, match=r"image of shape \(3, 32, 32\); the vision tower expects \(3, 64, 64\)"):
            CompressorVLAPolicy(config())(batch(size=32))

    def test_bad_window(self):
        with pytest.raises(ValueError, match="w=3: the window size must divide the patch grid 8x8"):
            config(compressor={"variant": "stc_src", "w": 3})

    def test_empty_instruction(self):
        with pytest.raises(ValueError, match="language_instruction must be a non-empty string, got ' '"):
            CompressorVLAPolicy(config())(batch(instruction=" "))

    def test_missing_key(self):
        td = batch()
        del td["observation", "state"]
        policy = CompressorVLAPolicy(config())
        with pytest.raises(KeyError, match=r"CompressorVLADecoder needs \('observation', 'state'\)"):
            policy(td)

    def test_non_finite_state_and_images_are_refused(self):
        policy = CompressorVLAPolicy(config())
        td = batch()
        td["observation", "state"][1, 2] = float("nan")
        with pytest.raises(ValueError, match=r"CompressorVLADecoder: \('observation', 'state'\) holds 1 non-finite value"):
            policy(td)
        td = batch()
        image = td["observation", "image", "base_camera"].float() / 255
        image[0, 0, 0, 0] = float("inf")
        td["observation", "image", "base_camera"] = image
        with pytest.raises(ValueError, match=r"CompressorVLAEncoder: \('observation', 'image', 'base_camera'\) holds 1 non-finite"):
            policy(td)

    def test_wrong_state_size(self):
        with pytest.raises(ValueError, match="state has size 5; the policy expects proprio_dim=7"):
            CompressorVLAPolicy(config(proprio_dim=7))(batch())

    def test_missing_checkpoint(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no Compressor-VLA checkpoint"):
            CompressorVLAPolicy.from_pretrained(tmp_path / "nope")

    def test_damaged_checkpoint_files_are_named(self, tmp_path):
        saved = CompressorVLAPolicy(config()).save_pretrained(tmp_path / "policy")
        weights = (saved / "model.safetensors").read_bytes()
        (saved / "model.safetensors").write_bytes(b"\xff" * 16 + weights[16:64])
        with pytest.raises(ValueError, match=r"policy/model.safetensors is not a readable safetensors file"):
            CompressorVLAPolicy.from_pretrained(saved)
        other = CompressorVLAPolicy(config(proprio_dim=7)).save_pretrained(tmp_path / "other")
        (saved / "model.safetensors").write_bytes((other / "model.safetensors").read_bytes())
        with pytest.raises(ValueError, match="does not hold the weights config.json describes"):
            CompressorVLAPolicy.from_pretrained(saved)
        (saved / "config.json").write_text("{ not json")
        with pytest.raises(ValueError, match=r"policy/config.json is not a Compressor-VLA policy config"):
            CompressorVLAPolicy.from_pretrained(saved)
        (other / "model.safetensors").unlink()
        with pytest.raises(FileNotFoundError, match="other is an incomplete policy: model.safetensors is missing"):
            CompressorVLAPolicy.from_pretrained(other)


class TestVocabulary:
    def test_the_policy_package_does_not_read_the_task_registry(self):
        """Registering a task must not change a new policy's vocabulary: the modules never import crl.envs."""
        import subprocess
        import sys

        code = ("import sys; from crl.modules import CompressorVLAPolicy, PolicyConfig; "
                "CompressorVLAPolicy(PolicyConfig(action_dim=4)); assert 'crl.envs' not in sys.modules, sorted(sys.modules)")
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr[-2000:]

    def test_default_vocabulary_is_fixed(self):
        """The default BPE's merges, frozen: every policy trained with it tokenises instructions the same way."""
        from crl.modules.language import load_tokenizer

        ids = load_tokenizer(None)("stack the red cube on top of the green cube", add_special_tokens=False)["input_ids"]
        # learnt from the six registered instructions; the policies trained with it must keep loading
        assert len(load_tokenizer(None)) == 353 and ids == [308, 261, 278, 265, 283, 338, 336, 261, 305, 265]
