# @package model
# YOLO-Z N (the S recipe at the N scale, for small machines): DenseNet + FPN, 3 anchors per level,
# extra-small exclusive maps (P2-P4; P5 dropped: the backbone and the neck stop at P4).
# Anchors "auto": a deterministic initial set now, fitted to the data at the start of training.
defaults:
  - backbone: densenet
  - neck: fpn
  - head: detect
  - _self_

name: yoloz_n
depth_multiple: 0.33
width_multiple: 0.25
levels: [2, 3, 4]
# The paper's exclusive layout: no map above P4 is computed (backbone and neck stop at P4).
unused_levels: drop
anchors_per_level: 3
anchors: auto
