# @package _global_
# Study variant: YOLO-Z (study_yoloz at `scale=`) with P5 kept in the exclusive layout (the
# backbone computes P5 and the FPN's top-down path starts there, with no head on P5), against
# the presets' paper layout that computes no P5.
defaults:
  - study_yoloz

model:
  unused_levels: keep
tags: [study, study_yoloz_keep]
