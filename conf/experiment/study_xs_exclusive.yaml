# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with the extra-small map replacing
# P5 (levels P2-P4; anchors fitted to the data).
defaults:
  - study_yolov5

model:
  levels: [2, 3, 4]
  anchors: auto
tags: [study, study_xs_exclusive]
