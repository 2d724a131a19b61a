# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with the extra-small map replacing
# P5 as the paper describes it (levels P2-P4, anchors fitted to the data; no P5 is computed:
# the backbone and the neck stop at P4). study_xs_exclusive_keep keeps P5 in the backbone and
# starts the neck's top-down path there.
defaults:
  - study_yolov5

model:
  levels: [2, 3, 4]
  unused_levels: drop
  anchors: auto
tags: [study, study_xs_exclusive]
