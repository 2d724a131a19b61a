# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with a DenseNet backbone.
defaults:
  - study_yolov5
  - override /model/backbone: densenet
tags: [study, study_densenet]
