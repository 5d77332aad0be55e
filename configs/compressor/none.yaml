# the OpenVLA-OFT baseline: every patch token through an MLP projector, nothing compressed
variant: none
k: 16
w: 2
num_heads: 8
query_norm: false  # no queries to normalise: read by the compressor variants only, here so that a budget setting it
                   # for every row (benchmarks/ablation.py --set compressor.query_norm=true) trains this row too
