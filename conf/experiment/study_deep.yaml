# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with the next scale's depth
# multiple ("deep"; model/multiples/deep_<scale>.yaml; at X the extrapolated 1.67).
defaults:
  - study_yolov5
  - override /model/multiples@model: deep_${scale}
tags: [study, study_deep]
