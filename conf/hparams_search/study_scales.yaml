# @package _global_
# The study's grid: YOLOv5 against YOLO-Z at every scale, one job each:
#   yoloz-train hparams_search=study_scales img_size=640 trainer.max_epochs=300
# then `yoloz-report runs/train/multirun/<date>_<time>`.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: yolov5_s,yolov5_m,yolov5_l,yolov5_x,yoloz_s,yoloz_m,yoloz_l,yoloz_x
