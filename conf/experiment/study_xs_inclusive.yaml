# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with an extra-small map added
# (levels P2-P5; anchors fitted to the data).
defaults:
  - study_yolov5

model:
  levels: [2, 3, 4, 5]
  anchors: auto
tags: [study, study_xs_inclusive]
