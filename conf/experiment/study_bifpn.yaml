# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with a BiFPN neck instead of PANet.
defaults:
  - study_yolov5
  - override /model/neck: bifpn
tags: [study, study_bifpn]
