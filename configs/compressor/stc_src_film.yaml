# ablation: FiLM instead of the additive hint in SRC too
variant: stc_src_film
k: 16
w: 2
num_heads: 8
