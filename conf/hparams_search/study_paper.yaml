# @package _global_
# The paper's variants at YOLOv5's default training, for a machine with 4 GPUs: the 16
# ablation variants (baseline, one change at a time, YOLO-Z) at the S, M, L and X scales,
# 640 px, 300 epochs (YOLOv5's defaults; the paper states no epochs, image size or batch
# size), each job on 4 GPUs with DDP (batch 16 in all, as the overlays set): 64 jobs.
#   yoloz-train hparams_search=study_paper data=path/to/cones/data.yaml
#   yoloz-report runs/train/multirun/<date>_<time>
defaults:
  - override /trainer: ddp

trainer:
  devices: 4
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      scale: s,m,l,x
      experiment: study_yolov5,study_resnet50,study_densenet,study_fpn,study_bifpn,study_xs_inclusive,study_xs_exclusive,study_xs_exclusive_keep,study_anchors3,study_anchors5,study_deep,study_wide,study_lr02,study_lr005,study_yoloz,study_yoloz_keep
