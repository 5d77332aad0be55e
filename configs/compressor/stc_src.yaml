# Compressor-VLA as in the paper: FiLM-guided STC (k queries) + additively guided SRC (w x w windows)
variant: stc_src
k: 16
w: 2
num_heads: 8
