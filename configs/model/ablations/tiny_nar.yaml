# The paper's ablation "NAR": all T plan steps decoded at once instead of autoregressively; the rest is tiny.yaml.
base: tiny
planning:
  decoding: nar
