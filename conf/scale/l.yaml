# @package scale
# The L scale of the study overlays (experiment=study_*): baseline yolov5_l,
# deep = depth of the next scale, wide = width of the next scale.
name: l
depth_multiple: 1.00
width_multiple: 1.00
next_depth_multiple: 1.33
next_width_multiple: 1.25
