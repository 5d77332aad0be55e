# ablation: the SRC pathway alone ((H/w)(W/w) tokens per image)
variant: src_only
k: 16
w: 2
num_heads: 8
hint_init: random  # SRC's additive hint at initialisation: random (the layers' default) or zero (starts unguided, as FiLM does)
query_norm: false  # true: LayerNorm the compressor's queries as its keys are (its attention is then not uniform at initialisation)
