# A scale where the language model dominates the policy's cost, for benchmarks/policy_latency.py (the paper's
# compute claim in wall time): a DINOv2 ViT-B/14 vision tower at 224 px (16x16 = 256 tokens per image) and a
# 1.0B-parameter LLaMA (TinyLlama's shape: width 2048, 22 layers, grouped-query attention with 4 KV heads),
# 2 cameras, chunk 8, 7-D actions: 512 visual tokens uncompressed, 160 with stc_src. Random weights, frozen
# (LoRA adapters merge at inference); architectures only, as configs/model/openvla_oft_7b.yaml.
vision:
  backbones: [dinov2]
  image_size: 224
  patch_size: 14
  pretrained: {}
  finetune: frozen
  hf_configs:
    dinov2: {image_size: 224, patch_size: 14, hidden_size: 768, num_hidden_layers: 12, num_attention_heads: 12, intermediate_size: 3072}
llm:
  pretrained: null
  tokenizer: null
  finetune: frozen
  hf_config: {vocab_size: 32000, hidden_size: 2048, intermediate_size: 5632, num_hidden_layers: 22, num_attention_heads: 32, num_key_value_heads: 4, max_position_embeddings: 2048}
text_encoder:
  pretrained: null
  tokenizer: null
  finetune: frozen
action_dim: 7
proprio_dim: 8
cameras: [agentview, wrist]
chunk_size: 8
lora_rank: 32
lora_alpha: 32
head_hidden: null
