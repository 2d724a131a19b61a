# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with 3 anchors per level generated
# from the data (auto-anchor) instead of YOLOv5's defaults.
defaults:
  - study_yolov5

model:
  anchors: auto
tags: [study, study_anchors3]
