# @package scale
# The X scale of the study overlays (experiment=study_*): baseline yolov5_x,
# deep = depth of the next scale, wide = width of the next scale (past X the series is
# extrapolated, as the study did).
# The scale table: yoloz.models.builder.scales() reads these values (the study report
# names a run's scale by them; the tests hold conf/model presets and multiples to them).
name: x
depth_multiple: 1.33
width_multiple: 1.25
next_depth_multiple: 1.67
next_width_multiple: 1.50
