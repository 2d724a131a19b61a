# @package _global_
# The study's ablation: one change at a time to the YOLOv5 baseline, one job per variant
# (conf/experiment/study_*.yaml), then the combined YOLO-Z, at the scale `scale=` (default s):
#   yoloz-train hparams_search=study_ablation scale=m trainer=gpu
#   yoloz-report runs/train/multirun/<date>_<time>
# 16 jobs per scale; every scale at once: add `scale=n,s,m,l,x` (or hparams_search=study_paper).
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      experiment: study_yolov5,study_resnet50,study_densenet,study_fpn,study_bifpn,study_xs_inclusive,study_xs_exclusive,study_xs_exclusive_keep,study_anchors3,study_anchors5,study_deep,study_wide,study_lr02,study_lr005,study_yoloz,study_yoloz_keep
