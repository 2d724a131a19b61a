hyp:
  optimizer: AdamW
  lr0: 0.016
  lrf: 0.01
  lr_schedule: linear
  momentum: 0.937
  nesterov: true
  weight_decay: 0.0005
  warmup_epochs: 1.0
  warmup_momentum: 0.8
  warmup_bias_lr: 0.1
  box: 0.05
  cls: 0.5
  obj: 1.0
  anchor_t: 4.0
  label_smoothing: 0.0
  balance: null
  hsv_h: 0.015
  hsv_s: 0.7
  hsv_v: 0.4
  degrees: 0.0
  translate: 0.1
  scale: 0.5
  shear: 0.0
  perspective: 0.0
  flipud: 0.0
  fliplr: 0.5
  mosaic: 1.0
  mixup: 0.0
  close_mosaic: 0
  min_box_side: 2.0
  min_box_area_ratio: 0.1
  max_box_aspect: 100.0
module:
  clip_grad_norm: 10.0
  ema_decay: 0.9999
  ema_tau: 2000.0
  warmup_min_iters: 100
  lr_lag: true
  max_nonfinite_steps: 5
  autoanchor: true
  anchor_generations: 1000
  anchor_init: kmeans
  freeze: null
  channels_last: auto
  compile: auto
  optimizer_impl: auto
  eval_cfg:
    conf_thres: 0.001
    iou_thres: 0.6
    max_det: 300
    multi_label: true
task_name: train
tags:
- study
- study_yolov5
seed: 1
optimized_metric: val/map50
img_size: 256
batch_size: 16
nominal_batch_size: 16
workers: 2
resume: null
init_from: null
test_after_fit: true
latency_images: 50
latency_warmup: 5
latency_channels_last: false
ckpt_every_n_steps: 50
save_period: -1
paths:
  runs_dir: runs/train
  output_dir: /work/main/runs/convergence/conv_yolov5-e25-lr0.016-i4000-seed1
model:
  backbone:
    name: cspdarknet
    weights: null
  neck:
    name: pan
  head:
    name: detect
  name: yolov5_n
  depth_multiple: 0.33
  width_multiple: 0.25
  levels:
  - 3
  - 4
  - 5
  anchors_per_level: 3
  anchors: default
data:
  _target_: yoloz.data.datamodule.YoloDataModule
  data: synthetic
  synthetic:
    num_images: 4000
    width: 640
    height: 384
    seed: 0
  img_size: 256
  batch_size: 16
  num_workers: 2
  hyp:
    optimizer: AdamW
    lr0: 0.016
    lrf: 0.01
    lr_schedule: linear
    momentum: 0.937
    nesterov: true
    weight_decay: 0.0005
    warmup_epochs: 1.0
    warmup_momentum: 0.8
    warmup_bias_lr: 0.1
    box: 0.05
    cls: 0.5
    obj: 1.0
    anchor_t: 4.0
    label_smoothing: 0.0
    balance: null
    hsv_h: 0.015
    hsv_s: 0.7
    hsv_v: 0.4
    degrees: 0.0
    translate: 0.1
    scale: 0.5
    shear: 0.0
    perspective: 0.0
    flipud: 0.0
    fliplr: 0.5
    mosaic: 1.0
    mixup: 0.0
    close_mosaic: 0
    min_box_side: 2.0
    min_box_area_ratio: 0.1
    max_box_aspect: 100.0
  rect_val: true
  single_cls: false
  cache_images: ram
  reduced_decode: false
  pin_memory: true
  persistent_workers: true
  seed: 1
scale:
  name: n
  depth_multiple: 0.33
  width_multiple: 0.25
  next_depth_multiple: 0.33
  next_width_multiple: 0.5
trainer:
  _target_: lightning.pytorch.Trainer
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  max_epochs: 25
  precision: 32-true
  sync_batchnorm: false
  log_every_n_steps: 10
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  deterministic: true
  benchmark: false
  enable_progress_bar: true
  enable_model_summary: false
  fast_dev_run: false
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
callbacks:
  model_checkpoint:
    _target_: yoloz.callbacks.RunCheckpoint
    dirpath: /work/main/runs/convergence/conv_yolov5-e25-lr0.016-i4000-seed1
    filename: best
    monitor: val/map50
    mode: max
    save_top_k: 1
    save_last: true
    auto_insert_metric_name: false
    enable_version_counter: false
    save_on_train_epoch_end: false
  last_checkpoint:
    _target_: yoloz.callbacks.RunCheckpoint
    dirpath: /work/main/runs/convergence/conv_yolov5-e25-lr0.016-i4000-seed1
    filename: last
    monitor: null
    save_top_k: 1
    every_n_train_steps: 50
    enable_version_counter: false
  size_binned_map:
    _target_: yoloz.callbacks.SizeBinnedMAPCallback
  results:
    _target_: yoloz.callbacks.ResultsCallback
    dirpath: /work/main/runs/convergence/conv_yolov5-e25-lr0.016-i4000-seed1
    plot: true
    verbose: true
  labels_plot:
    _target_: yoloz.callbacks.run_plots.LabelsPlot
    dirpath: /work/main/runs/convergence/conv_yolov5-e25-lr0.016-i4000-seed1
  train_batch_plot:
    _target_: yoloz.callbacks.run_plots.TrainBatchPlot
    dirpath: /work/main/runs/convergence/conv_yolov5-e25-lr0.016-i4000-seed1
    num_batches: 3
logger:
  csv:
    _target_: yoloz.callbacks.csv_history.CSVLogger
    save_dir: /work/main/runs/convergence/conv_yolov5-e25-lr0.016-i4000-seed1
    name: ''
    version: ''
    flush_logs_every_n_steps: 1
