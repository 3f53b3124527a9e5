# The paper's sigmoid focal loss on S_f instead of tiny's softmax cross-entropy over the M modes (measured at the
# demo budget, docs/experiments.md "Depth supervision and the mode classifier": with focal the score head stayed
# near uniform and picked the closest mode on 35 % of val frames); the rest is tiny.yaml.
base: tiny
loss:
  classification: focal
