"""Loading pretrained backbones by path, and LoRA on them, with tiny transformers models saved locally."""

import pytest
import torch
from transformers import Dinov2Config, Dinov2Model, LlamaConfig, LlamaModel, SiglipVisionConfig, SiglipVisionModel

from crl import keys
from crl.modules import CompressorVLAPolicy, PolicyConfig
from crl.modules.language import build_byte_tokenizer

from .test_policy import batch


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """Tiny 'pretrained' LLaMA (with its tokenizer), DINOv2 and SigLIP, saved with save_pretrained."""
    root = tmp_path_factory.mktemp("hub")
    torch.manual_seed(0)
    tokenizer = build_byte_tokenizer()
    llm = LlamaModel(LlamaConfig(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                 num_attention_heads=4, num_key_value_heads=4))
    llm.save_pretrained(root / "llama")
    tokenizer.save_pretrained(root / "llama")
    vision = dict(image_size=64, patch_size=16, hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64)
    Dinov2Model(Dinov2Config(**vision)).save_pretrained(root / "dinov2")
    SiglipVisionModel(SiglipVisionConfig(**vision)).save_pretrained(root / "siglip")
    return root


def pretrained_config(root, **kw):
    fields = dict(
        action_dim=4,
        chunk_size=4,
        proprio_dim=5,
        vision=dict(backbones=["dinov2", "siglip"], pretrained={"dinov2": str(root / "dinov2"), "siglip": str(root / "siglip")}),
        llm=dict(pretrained=str(root / "llama")),
        compressor=dict(variant="stc_src", k=4, w=2, num_heads=4),
        lora_rank=4,
    )
    return PolicyConfig(**{**fields, **kw})


class TestPretrained:
    def test_weights_load_by_path(self, pretrained):
        policy = CompressorVLAPolicy(pretrained_config(pretrained, llm=dict(pretrained=str(pretrained / "llama"), finetune="full"),
                                                       vision=dict(backbones=["dinov2"], pretrained={"dinov2": str(pretrained / "dinov2")}, finetune="full")))
        source = LlamaModel.from_pretrained(pretrained / "llama")
        assert torch.equal(policy.model.language_model.embed_tokens.weight, source.embed_tokens.weight)
        dino = Dinov2Model.from_pretrained(pretrained / "dinov2")
        loaded = policy.model.vision_tower.backbones[0].model.state_dict()
        assert all(torch.equal(loaded[k], v) for k, v in dino.state_dict().items())
        # the geometry comes from the pretrained model: 64 px / 16 -> a 4x4 grid
        assert policy.config.vision.image_size == 64 and policy.config.vision.grid == (4, 4)

    def test_fused_features_concatenate(self, pretrained):
        policy = CompressorVLAPolicy(pretrained_config(pretrained))
        assert policy.model.vision_tower.dim == 32 + 32
        out = policy(batch(2, size=64))
        assert out[keys.VISUAL_TOKENS_KEY].shape == (2, 4 + 4, 64)  # k=4 + (4/2)^2 windows, LLM width 64

    def test_lora_trains_only_adapters_and_new_parts(self, pretrained):
        policy = CompressorVLAPolicy(pretrained_config(pretrained))
        trainable = [n for n, p in policy.model.named_parameters() if p.requires_grad]
        pretrained_parts = ("language_model.", "vision_tower.")
        assert trainable and all("lora_" in n for n in trainable if n.startswith(pretrained_parts))
        assert any("lora_" in n for n in trainable if n.startswith("language_model."))
        assert any("lora_" in n for n in trainable if n.startswith("vision_tower."))
        for part in ("compressor.", "multi_modal_projector.", "proprio_projector.", "action_head.", "action_queries"):
            params = [p for n, p in policy.model.named_parameters() if n.startswith(part)]
            assert params and all(p.requires_grad for p in params), part
        frozen = [n for n, p in policy.model.named_parameters() if not p.requires_grad]
        assert frozen and all(n.startswith(pretrained_parts) for n in frozen)
        # and a backward pass leaves the frozen weights without gradient
        policy(batch(2, size=64))[keys.ACTION_CHUNK_NORMALIZED_KEY].sum().backward()
        assert all(p.grad is None for p in policy.model.parameters() if not p.requires_grad)

    def test_lora_round_trip_without_the_source_files(self, pretrained, tmp_path):
        policy = CompressorVLAPolicy(pretrained_config(pretrained)).eval()
        with torch.no_grad():  # LoRA B starts at zero: move it so the round trip has something to keep
            for name, p in policy.model.named_parameters():
                if "lora_B" in name:
                    p.normal_(std=0.02)
        td = batch(2, size=64)
        before = policy(td.clone())[keys.ACTION_CHUNK_KEY]
        policy.save_pretrained(tmp_path / "ckpt")
        loaded = CompressorVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
        assert loaded.config.llm.finetune == "lora" and loaded.config.llm.pretrained is None
        assert torch.equal(before, loaded(td.clone())[keys.ACTION_CHUNK_KEY])

    def test_mismatched_grids(self, pretrained, tmp_path):
        SiglipVisionModel(SiglipVisionConfig(image_size=64, patch_size=8, hidden_size=32, num_hidden_layers=1,
                                             num_attention_heads=2, intermediate_size=64)).save_pretrained(tmp_path / "siglip8")
        cfg = pretrained_config(pretrained, vision=dict(backbones=["dinov2", "siglip"], pretrained={"dinov2": str(pretrained / "dinov2"), "siglip": str(tmp_path / "siglip8")}))
        with pytest.raises(ValueError, match="must share one patch grid"):
            CompressorVLAPolicy(cfg)
