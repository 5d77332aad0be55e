# the OpenVLA-OFT baseline: every patch token through an MLP projector, nothing compressed
variant: none
k: 16
w: 2
num_heads: 8
