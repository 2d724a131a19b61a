# YOLOv5 hyp.scratch-low: training values (read by the optimiser, schedule and loss) and the
# augmentation pipeline of yoloz.data. Override on the command line, e.g. hyp.mosaic=0.5.
# This file is the one source of every hyp default: yoloz.schema types the keys (a misspelled
# one is an error) and fills the keys another hyp file or a Python dict leaves out from here.

# Optimiser and schedule
optimizer: SGD  # SGD, Adam or AdamW
lr0: 0.01  # initial learning rate (SGD)
lrf: 0.01  # final learning rate = lr0 * lrf
lr_schedule: linear  # per-epoch decay to lrf: linear or cosine (v5.0's one-cycle)
momentum: 0.937  # SGD momentum / Adam beta1
nesterov: true  # Nesterov momentum (SGD only)
weight_decay: 0.0005
warmup_epochs: 3.0
warmup_momentum: 0.8
warmup_bias_lr: 0.1

# Loss
box: 0.05  # box loss gain
cls: 0.5  # class loss gain
obj: 1.0  # objectness loss gain
anchor_t: 4.0  # anchor-multiple threshold of the target assignment
label_smoothing: 0.0
balance: null  # objectness weight per level, finest first; null: YOLOv5's for the level count

# Photometric augmentation
hsv_h: 0.015  # hue gain range 1 +/- hsv_h (multiplies OpenCV hue, as YOLOv5)
hsv_s: 0.7  # saturation gain range 1 +/- hsv_s
hsv_v: 0.4  # value gain range 1 +/- hsv_v

# Geometric augmentation
degrees: 0.0  # rotation +/- degrees
translate: 0.1  # translation +/- fraction of the image size
scale: 0.5  # scale gain range 1 +/- scale
shear: 0.0  # shear +/- degrees
perspective: 0.0  # perspective coefficient (0 to 0.001)
flipud: 0.0  # probability of a vertical flip
fliplr: 0.5  # probability of a horizontal flip
mosaic: 1.0  # probability of a 4-image mosaic
mixup: 0.0  # probability of mixing two mosaics
close_mosaic: 0  # switch mosaic off for the last N epochs (0: never)

# Boxes dropped after the geometric transforms (counted; see YoloDataModule.box_filter_counts)
# YOLOv5's box_candidates (wh_thr 2, area_thr 0.1, ar_thr 100): a box is kept when its width
# and height exceed min_box_side, its visible / unclipped area exceeds min_box_area_ratio and
# max(w/h, h/w) is below max_box_aspect. Boxes of 2 px or less stay in the image unlabelled.
min_box_side: 2.0  # pixels; the box must be wider and higher than this
min_box_area_ratio: 0.1  # visible / unclipped area must exceed this (drops boxes cut off by the crop)
max_box_aspect: 100.0  # max(w/h, h/w) must be below this
