# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with a ResNet-50 backbone.
defaults:
  - study_yolov5
  - override /model/backbone: resnet50
tags: [study, study_resnet50]
