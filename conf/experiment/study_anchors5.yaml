# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with 5 anchors per level,
# generated from the data (auto-anchor).
defaults:
  - study_yolov5

model:
  anchors_per_level: 5
  anchors: auto
tags: [study, study_anchors5]
