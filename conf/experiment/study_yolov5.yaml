# @package _global_
# Study baseline: YOLOv5 v6 (CSPDarknet + PANet, P3-P5, default anchors) at the scale chosen by
# `scale=` (n, s, m, l, x; default s), with the study's protocol: train.yaml's img_size (YOLOv5's
# default), batch 16, 300 epochs.
# Every other study_* overlay starts from this one and changes one thing:
#   yoloz-train experiment=study_deep scale=m
defaults:
  - override /model: yolov5_${scale}

tags: [study, study_yolov5]
batch_size: 16
trainer:
  max_epochs: 300
