# @package scale
# The N scale of the study overlays (experiment=study_*): baseline yolov5_n,
# deep = depth of the next scale, wide = width of the next scale.
# The scale table: yoloz.models.builder.scales() reads these values (the study report
# names a run's scale by them; the tests hold conf/model presets and multiples to them).
name: n
depth_multiple: 0.33
width_multiple: 0.25
next_depth_multiple: 0.33
next_width_multiple: 0.50
