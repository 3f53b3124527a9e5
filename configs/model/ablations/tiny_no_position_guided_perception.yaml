# The paper's ablation "w/o position-guided perception": image / BEV / agent cross-attention from the mode queries
# without the anchors' guiding points; the rest is tiny.yaml.
base: tiny
planning:
  position_guided_perception: false
