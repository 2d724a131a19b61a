# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with an FPN neck instead of PANet.
defaults:
  - study_yolov5
  - override /model/neck: fpn
tags: [study, study_fpn]
