# ablation: the STC pathway alone (k tokens per image)
variant: stc_only
k: 16
w: 2
num_heads: 8
