# One process on the CPU, full precision.
defaults:
  - default

accelerator: cpu
devices: 1
precision: 32-true
deterministic: true
benchmark: false
