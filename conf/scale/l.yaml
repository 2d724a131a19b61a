# @package scale
# The L scale of the study overlays (experiment=study_*): baseline yolov5_l,
# deep = depth of the next scale, wide = width of the next scale.
# The scale table: yoloz.models.builder.scales() reads these values (the study report
# names a run's scale by them; the tests hold conf/model presets and multiples to them).
name: l
depth_multiple: 1.00
width_multiple: 1.00
next_depth_multiple: 1.33
next_width_multiple: 1.25
