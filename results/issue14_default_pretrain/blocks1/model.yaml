base: tiny
lss:
  blocks: 1
