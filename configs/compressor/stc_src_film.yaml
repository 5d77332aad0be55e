# ablation: FiLM instead of the additive hint in SRC too
variant: stc_src_film
k: 16
w: 2
num_heads: 8
query_norm: false  # true: LayerNorm the compressor's queries as its keys are (its attention is then not uniform at initialisation)
