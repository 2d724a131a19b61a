# @package _global_
# Study variant: the baseline (study_yolov5 at `scale=`) with the next scale's width
# multiple ("wide"; model/multiples/wide_<scale>.yaml; at X the extrapolated 1.50).
defaults:
  - study_yolov5
  - override /model/multiples@model: wide_${scale}
tags: [study, study_wide]
