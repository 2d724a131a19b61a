# @package scale
# The M scale of the study overlays (experiment=study_*): baseline yolov5_m,
# deep = depth of the next scale, wide = width of the next scale.
# The scale table: yoloz.models.builder.scales() reads these values (the study report
# names a run's scale by them; the tests hold conf/model presets and multiples to them).
name: m
depth_multiple: 0.67
width_multiple: 0.75
next_depth_multiple: 1.00
next_width_multiple: 1.00
