# python scripts/flops.py output=flops.json [text_tokens=20] [model=openvla_oft_7b]
defaults:
  - model: openvla_oft_7b
  - _self_

output: flops.json
# instruction length in LLM tokens: 20 makes the uncompressed OFT sequence 590 tokens
# (BOS + 2 x 256 patches + proprio + 20 + 8 x 7 action placeholders)
text_tokens: 20

hydra:
  run:
    dir: outputs/flops/${now:%Y-%m-%d_%H-%M-%S}
