# @package _global_
# Study result: YOLO-Z at the scale chosen by `scale=` (the study's Table 1: S = DenseNet + FPN,
# 3 anchors; M, L = DenseNet + FPN, 5 anchors; X = DenseNet + BiFPN, 5 anchors; all on the
# extra-small exclusive maps P2-P4), with the protocol of study_yolov5.
defaults:
  - override /model: yoloz_${scale}

tags: [study, study_yoloz]
batch_size: 16
trainer:
  max_epochs: 300
