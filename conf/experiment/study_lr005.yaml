# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with half the initial learning
# rate (the study's lr 0.005 against 0.01).
defaults:
  - study_yolov5

hyp:
  lr0: 0.005
tags: [study, study_lr005]
