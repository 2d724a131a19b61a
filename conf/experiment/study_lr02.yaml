# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with twice the initial learning
# rate (the study's lr 0.02 against 0.01).
defaults:
  - study_yolov5

hyp:
  lr0: 0.02
tags: [study, study_lr02]
