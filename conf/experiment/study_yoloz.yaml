# @package _global_
# Study result: YOLO-Z S (DenseNet + FPN, 3 anchors, extra-small exclusive map).
defaults:
  - override /model: yoloz_s

tags: [study, study_yoloz_s]
img_size: 640
batch_size: 16
trainer:
  max_epochs: 300
