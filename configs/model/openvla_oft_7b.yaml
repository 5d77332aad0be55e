# Paper scale (OpenVLA-OFT): DINOv2 ViT-L/14 + SigLIP so400m/14 at 224 px, fused per patch
# (16x16 = 256 tokens per image), LLaMA-2-7B, 2 images, chunk 8, 7-D actions, 8-D proprio.
# Architectures only: set vision.pretrained / llm.pretrained to load weights (by name or path).
vision:
  backbones: [dinov2, siglip]
  image_size: 224
  patch_size: 14
  pretrained: {}
  finetune: lora
  hf_configs:
    dinov2: {image_size: 224, patch_size: 14, hidden_size: 1024, num_hidden_layers: 24, num_attention_heads: 16, intermediate_size: 4096}
    siglip: {image_size: 224, patch_size: 14, hidden_size: 1152, num_hidden_layers: 27, num_attention_heads: 16, intermediate_size: 4304, vision_use_head: false}
llm:
  pretrained: null
  tokenizer: null
  finetune: lora
  hf_config: {vocab_size: 32000, hidden_size: 4096, intermediate_size: 11008, num_hidden_layers: 32, num_attention_heads: 32, num_key_value_heads: 32, max_position_embeddings: 4096}
text_encoder:          # null: the LLM's own input embeddings of the instruction, as the paper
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
