# @package scale
# The X scale of the study overlays (experiment=study_*): baseline yolov5_x,
# deep = depth of the next scale, wide = width of the next scale (past X the series is
# extrapolated: 1.67 / 1.50, as the study did).
name: x
depth_multiple: 1.33
width_multiple: 1.25
next_depth_multiple: 1.67
next_width_multiple: 1.50
