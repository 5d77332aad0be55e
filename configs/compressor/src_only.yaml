# ablation: the SRC pathway alone ((H/w)(W/w) tokens per image)
variant: src_only
k: 16
w: 2
num_heads: 8
