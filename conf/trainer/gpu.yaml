# One GPU, mixed precision.
defaults:
  - default

accelerator: gpu
devices: 1
precision: 16-mixed
benchmark: true
# as the default trainer on a GPU (cudnn.benchmark picks kernels by timing: not deterministic)
deterministic: false
