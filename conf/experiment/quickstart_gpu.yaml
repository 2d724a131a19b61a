# @package _global_
# The GPU quickstart (applied by bare `yoloz-train` on a CUDA machine, with model yoloz_s):
# the YOLOv5 recipe at train.yaml's img_size, mixed precision, 100 epochs on the synthetic cones.
tags: [quickstart, gpu]
batch_size: 16
nominal_batch_size: 64
workers: 8
trainer:
  max_epochs: 100
