# yoloz-detect: run a trained checkpoint on an image, a folder of images/videos, or a video.
#   yoloz-detect ckpt=runs/train/<run>/best.ckpt source=path/to/images
#   yoloz-detect ckpt=best.ckpt source=lap.mp4 conf_thres=0.4 device=cuda
#   yoloz-detect ckpt=runs/train/<run>/best_onnx source=frames/ backend=onnxruntime
#   yoloz-detect ckpt=best.ckpt source=frames/ 'classes=[0,1]' save_conf=true save_crop=true
# Outputs go to out_dir (default runs/detect/<date>_<time>): annotated images/videos,
# labels/<name>.txt (YOLO label rows, 5 columns; a 6th with the confidence under save_conf),
# crops/<class>/<name>.jpg under save_crop, and detections.json (file names, pixel boxes).
# Webcams (source=0) and URLs are not supported: give files, folders, videos or a glob.
defaults:
  - hydra: default
  - _self_

task_name: detect
# Plugin modules to import before anything is built (a team's own backbones, necks, heads
# registered with @NECKS.register(...)), e.g. plugins=[mylab.necks]; installed plugins with a
# yoloz.plugins entry point need no entry here (docs/architecture.md, "Plugins").
plugins: []
# A yoloz-train checkpoint, or a yoloz-export folder/model file (then backend= picks its
# runtime, a row of yoloz.export.formats.BACKENDS, a plugin's too; auto: by the file).
ckpt: ???
backend: auto
source: ???

# Network input: the long side in pixels (multiple of 32); null uses the training image size.
img_size: null
conf_thres: 0.25
iou_thres: 0.45
max_det: 1000
agnostic_nms: false
# Keep only these class indices, e.g. [0, 2] (null keeps all).
classes: null
# auto (CUDA when present, else CPU), cpu, cuda, cuda:N. half: float16 on a GPU.
device: auto
half: false

# The names of YOLOv5's detect.py.
save_images: true
save_txt: true
save_conf: false
save_crop: false
save_json: true
hide_labels: false
hide_conf: false
# Box line width in pixels; null scales it with the image size.
line_width: null

# Sliced inference (yoloz.slicing): tiles of `size` original pixels sharing `overlap` of their
# side, each letterboxed to img_size, plus the whole image (`full`), merged by class-aware NMS
# at `merge_iou` (null: iou_thres; `agnostic`: across classes). `drop_cut`: a tile's boxes that
# touch its edges inside the image are dropped (the neighbour or the whole image has them).
# `slice=true` turns it on:
#   yoloz-detect ckpt=best.ckpt source=frames/ slice=true slice.size=640 slice.overlap=0.2
slice:
  enabled: false
  size: 640
  overlap: 0.2
  full: true
  merge_iou: null
  agnostic: false
  drop_cut: true

out_dir: ${paths.output_dir}
paths:
  runs_dir: runs/detect
  output_dir: ${hydra:runtime.output_dir}
