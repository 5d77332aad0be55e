# ablation: no instruction in either pathway
variant: no_guidance
k: 16
w: 2
num_heads: 8
