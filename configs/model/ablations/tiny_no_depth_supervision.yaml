# Depth supervision off: LSS's depth distribution learned only through the BEV and box losses (as before BEVDepth;
# BEVDepth measured such depth stays near random); the rest is tiny.yaml.
base: tiny
loss:
  lambda_depth: 0.0
