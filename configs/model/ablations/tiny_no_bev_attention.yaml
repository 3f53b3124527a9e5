# The paper's ablation "w/o bev cross-attention": the mode queries skip the bev cross-attention; the rest is tiny.yaml.
base: tiny
planning:
  bev_attention: false
