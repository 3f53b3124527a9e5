# The paper's ablation "w/o agent cross-attention": the mode queries skip the agent cross-attention; the rest is tiny.yaml.
base: tiny
planning:
  agent_attention: false
