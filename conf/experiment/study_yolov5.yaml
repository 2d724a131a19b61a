# @package _global_
# Study baseline: YOLOv5 v6 S (CSPDarknet + PANet, P3-P5, default anchors).
defaults:
  - override /model: yolov5_s

tags: [study, study_yolov5_s]
img_size: 640
batch_size: 16
trainer:
  max_epochs: 300
