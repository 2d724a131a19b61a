# yoloz-train. Bare `yoloz-train` is the quickstart: the synthetic cones, a YOLO-Z model sized
# for the machine (yoloz_s at 640 on a GPU; yoloz_n at 256 on the CPU, see
# experiment/quickstart_cpu.yaml), then the test table of the best checkpoint. The command makes
# that choice (it adds experiment=quickstart_<gpu|cpu> and the model when the command line names
# no experiment, sweep or resume) and prints it; this file composes the same on every machine.
# Every value can be overridden on the command line, e.g.
#   yoloz-train model=yoloz_m data=path/to/data.yaml trainer=ddp trainer.devices=4 hyp.lr0=0.02
# `${yoloz.on_gpu:A,B}` (values only) is A when a CUDA device is present, else B. The values below
# are the YOLOv5 recipe; `experiment=none` keeps it.
defaults:
  # Typed, closed hyp and module nodes (yoloz.schema: a misspelled key is an error), holding the
  # defaults of hyp/scratch_low.yaml and of the module node below.
  - schema/hyp
  - schema/module
  - _self_
  - model: yoloz_s
  # The study overlays' deep/wide multiples (model/multiples/*.yaml), set by experiment=study_*.
  - model/multiples@model: null
  - data: synthetic_cones
  # Scale of the study overlays (experiment=study_*): n, s, m, l or x.
  - scale: s
  - hyp: scratch_low
  - trainer: default
  - callbacks: default
  - logger: csv
  - hydra: default
  # Overlays that set several values at once (a study variant, a paper result, the quickstart
  # that yoloz-train picks for the machine).
  - experiment: none
  - hparams_search: null

task_name: train
# Plugin modules to import before anything is built (a team's own backbones, necks, heads
# registered with @NECKS.register(...)), e.g. plugins=[mylab.necks]; installed plugins with a
# yoloz.plugins entry point need no entry here (docs/architecture.md, "Plugins").
plugins: []
tags: []
seed: 0
# What each job returns to a sweeper (hparams_search=optuna_lr maximises it): a metric that
# best.ckpt is chosen by (val/map50: its best val mAP@0.5), or test/<key> of the test results
# of best.ckpt (test/map50, test/map50_small, ...); null returns nothing.
optimized_metric: val/map50
# Registered metrics computed beside the size-binned mAP in validation and in the test after fit
# (callbacks/size_binned_map.yaml), e.g. plugins=[mylab.metrics] metrics=[boxes_per_image]: a
# figure is logged as val/<key>, a results.csv column and, for the test, in results.json.
metrics: []

# Training image size (square, multiple of 32) and the global batch (all devices together).
img_size: 640
batch_size: 16
# Gradients are accumulated to this batch (YOLOv5: 64); weight decay is scaled to it.
nominal_batch_size: 64
workers: ${yoloz.on_gpu:8,2}

# resume: a last.ckpt path, or "last" for the newest run under paths.runs_dir.
resume: null
# init_from: start a new run from the weights of a yoloz .ckpt or an official YOLOv5 .pt
# (yolov5s.pt ...): every tensor whose name and shape match is loaded, the rest is reported.
init_from: null
# Evaluate best.ckpt on the test split after fit and write results.json, with the batch-1
# latency protocol of yoloz-test (the same node: a fused copy of the model, `warmup` untimed
# test images, then `num_images` timed ones; yoloz.settings.LatencySettings).
test_after_fit: true
latency:
  num_images: 100
  warmup: 10
  half: true  # fp16 on a GPU (ignored on the CPU)
  channels_last: false  # channels-last memory format (faster CPU convolutions)
# last.ckpt is also written every this many optimiser steps (mid-epoch crash safety).
ckpt_every_n_steps: 50
# epoch<E>.ckpt (E: the 0-based epoch just trained) after every save_period-th epoch, all kept
# (YOLOv5's --save-period); -1 (or 0): none.
save_period: -1

# YoloZModule arguments besides model, data and hyp.
module:
  clip_grad_norm: 10.0
  ema_decay: 0.9999
  ema_tau: 2000.0
  warmup_min_iters: 100
  # YOLOv5's schedule runs one epoch behind: its train.py sets `scheduler.last_epoch =
  # start_epoch - 1`, so after warm-up epoch e >= 1 trains at lr0 * f(e - 1). true keeps that
  # (the baseline is YOLOv5's code); false trains epoch e at f(e).
  lr_lag: true
  max_nonfinite_steps: 5
  autoanchor: true
  anchor_generations: 1000
  # Start of the anchor evolution: kmeans (YOLOv5's whitened k-means, lowest distortion of 30
  # runs) or fittest (the fittest of k-means++ starts in pixel and log space; README).
  anchor_init: kmeans
  # Parameters kept at their initial values (YOLOv5's --freeze; docs/yolov5.md): null or 0
  # freezes nothing; N the backbone's first N units (its stem and stages in forward order:
  # CSPDarknet's 5 are the whole backbone); backbone, backbone+neck, or a list of module
  # prefixes such as [backbone.stem, backbone.stages.p2]. BatchNorm statistics still update.
  freeze: null
  # Speed only (yoloz.acceleration; README, Training speed): true, false or auto, which picks
  # what was measured to help on the device. channels_last: the memory format of model and
  # batches (auto: on); compile: torch.compile of the training forward (auto: on for CUDA with
  # Triton, off on the CPU); optimizer_impl: fused, foreach, for_loop or auto (fused).
  channels_last: auto
  compile: auto
  optimizer_impl: auto
  eval_cfg:
    conf_thres: 0.001
    iou_thres: 0.6
    max_det: 300
    multi_label: true  # YOLOv5's val.py: every class above conf_thres is a candidate

paths:
  runs_dir: runs/train
  output_dir: ${hydra:runtime.output_dir}
