# @package _global_
# The CPU quickstart (applied by bare `yoloz-train` on a machine without a GPU, with model
# yoloz_n) on the synthetic cones; its measured duration is stated once, in the line the command
# prints (QUICKSTART_DURATION in yoloz). Short-run choices: 256 px, no gradient accumulation
# (nominal batch = batch), AdamW, one warm-up epoch, 36 epochs.
# Reproduce it anywhere with `yoloz-train model=yoloz_n trainer=cpu experiment=quickstart_cpu`.
tags: [quickstart, cpu]
img_size: 256
batch_size: 16
nominal_batch_size: 16
workers: 2
hyp:
  optimizer: AdamW
  lr0: 0.002
  warmup_epochs: 1.0
module:
  warmup_min_iters: 10
trainer:
  max_epochs: 36
