# @package _global_
# Study variant: study_xs_exclusive with P5 kept (levels P2-P4; the backbone computes P5 and
# the neck's top-down path starts there, with no head on P5).
defaults:
  - study_xs_exclusive

model:
  unused_levels: keep
tags: [study, study_xs_exclusive_keep]
