# The paper's ablation "w/o image cross-attention": the mode queries skip the image cross-attention; the rest is tiny.yaml.
base: tiny
planning:
  image_attention: false
