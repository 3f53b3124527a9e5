# The paper's ablation "w/o position-guided planning": each step regresses its plan point itself instead of an
# offset from the guiding point; the rest is tiny.yaml.
base: tiny
planning:
  position_guided_planning: false
