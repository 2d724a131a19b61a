# @package _global_
# No overlay: the plain YOLOv5 recipe of train.yaml (its img_size, SGD, nominal batch 64, 300
# epochs).
