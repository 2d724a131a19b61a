# @package _global_
# The paper-era recipe: YOLOv5 release v5.0 (April 2021), the code the YOLO-Z study trained
# with: its data/hyp.scratch.yaml plus the train.py choices that later releases changed. Only
# the training recipe changes; the architecture stays the v6 one of conf/model (6x6 stem conv
# and SPPF where v5.0 had Focus and SPP): v6 models trained as in v5.0, not a v5.0 replica.
# Differences from scratch_low (v6/v7): lrf 0.2 with the cosine one-cycle decay, warm-up of at
# least 1000 iterations, no gradient clipping, and v5.0's box filter (2 px sides, aspect 20).
# `hyp=scratch_v5` sets values outside the hyp node (module.*), hence the global package; it
# comes after train.yaml's _self_ in the defaults list, so its values win over train.yaml's,
# but an experiment overlay comes later still: experiment=quickstart_cpu (the CPU default)
# resets optimizer, lr0, warmup_epochs and warmup_min_iters, so pair this recipe with
# experiment=none or a study_* experiment, e.g. `yoloz-train hyp=scratch_v5 experiment=none`.
# The keys left out here (nesterov, balance) keep scratch_low's values: the typed hyp node of
# yoloz.schema holds every key before this file merges in.
hyp:
  # Optimiser and schedule
  optimizer: SGD  # v5.0 default (Nesterov, as build_optimizer)
  lr0: 0.01  # initial learning rate (SGD)
  lrf: 0.2  # final learning rate = lr0 * lrf (v6/v7: 0.01)
  lr_schedule: cosine  # v5.0 one-cycle: ((1 - cos(pi e / E)) / 2) * (lrf - 1) + 1
  momentum: 0.937  # SGD momentum / Adam beta1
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
  close_mosaic: 0  # v5.0 keeps mosaic on to the last epoch

  # Boxes dropped after the geometric transforms: v5.0's box_candidates (wh_thr 2 px,
  # ar_thr 20, area_thr 0.1); scratch_low (v6/v7) allows aspects up to 100.
  max_box_aspect: 20.0  # max(w/h, h/w) must be below this

module:
  warmup_min_iters: 1000  # v5.0: max(round(warmup_epochs * batches), 1000)
  clip_grad_norm: null  # v5.0 does not clip gradients (later releases clip at norm 10)
