# yoloz-test: evaluate a checkpoint on a dataset's test split (val when there is none).
#   yoloz-test ckpt=runs/train/<run>/best.ckpt
#   yoloz-test ckpt=best.ckpt data=path/to/data.yaml trainer=gpu
#   yoloz-test backend=onnxruntime model_file=runs/train/<run>/best_onnx   # a yoloz-export
# Writes into runs/test/<date>_<time>: results.json, predictions.json (COCO results format,
# plus each image's path as "file_name"), metrics.csv and the plots pr_curves.png,
# F1_curve.png, P_curve.png, R_curve.png, map50_by_size.png, confusion_matrix.png,
# val_batch{0,1,2}_labels.jpg / _pred.jpg (plots=false: none of the plots).
defaults:
  - _self_
  # No data group: the dataset of the checkpoint's training run (config.yaml next to it).
  # data=synthetic_cones, data=yolo data.path=X or data=X/data.yaml choose another one.
  - data: null
  - trainer: default
  # The test's Lightning callbacks (conf/test_callbacks/default.yaml): mAP, latency, test files
  # and batch plots, configured by the keys below.
  - test_callbacks@callbacks: default
  - hydra: default

task_name: test
# Plugin modules to import before anything is built (a team's own backbones, necks, heads
# registered with @NECKS.register(...)), e.g. plugins=[mylab.necks]; installed plugins with a
# yoloz.plugins entry point need no entry here (docs/architecture.md, "Plugins").
plugins: []
# A yoloz-train checkpoint (backend=torch), or model_file= of yoloz-export with its runtime.
ckpt: null
# torch, or a runtime of yoloz.export.formats.BACKENDS (onnxruntime, openvino, torchscript,
# tensorrt on CUDA, a plugin's) for model_file=. An export is tested on the
# dataset of the checkpoint it was exported from (its config.yaml), unless data= is given.
backend: torch
model_file: null

# Network input size; null uses the checkpoint's training image size.
img_size: null
batch_size: 16
workers: 2

# Evaluation NMS (YOLOv5's val.py settings; multi_label: every class above conf_thres is a
# candidate of its own).
conf_thres: 0.001
iou_thres: 0.6
max_det: 300
multi_label: true

# Classes averaged again into the *_subset metrics. "auto": yellow and blue for a cone dataset
# (the study's average), none otherwise; or a list of class names, or null for none.
class_subset: auto
# COCO size bins in squared pixels of the original image: small < 32^2 <= medium < 96^2 <= large.
area_edges: [1024, 9216]
# Confusion matrix thresholds (detection settings).
confusion_conf: 0.25
confusion_iou: 0.45
# Registered metrics computed beside the size-binned mAP, P/R at best F1 and the confusion
# matrix (which always run): a plugin's @METRICS.register("boxes_per_image") module, e.g.
#   yoloz-test ckpt=best.ckpt plugins=[mylab.metrics] metrics=[boxes_per_image]
# Their figures join results.json, metrics.csv and the table (docs/architecture.md, "Adding a
# metric").
metrics: []

# Batch-1 latency protocol: a fused copy of the model, warm-up then timed test images.
latency:
  num_images: 100
  warmup: 10
  half: true  # fp16 on a GPU (ignored on the CPU)
  channels_last: false  # channels-last memory format (faster CPU convolutions)

# The mAP callback's plots and the val_batch mosaics (false: none).
plots: true

# The callbacks node (conf/test_callbacks/default.yaml) takes more Lightning callbacks, in order:
# a Hydra `_target_` node, as in train's conf/callbacks/, or `name:` of a callback registered
# with @CALLBACKS.register(...); ~callbacks.<entry> drops one of the test's own:
#   yoloz-test ckpt=best.ckpt +callbacks.timer._target_=lightning.pytorch.callbacks.Timer
#   yoloz-test ckpt=best.ckpt plugins=[mylab.callbacks] +callbacks.mine.name=mine
#   yoloz-test ckpt=best.ckpt ~callbacks.latency

# Sliced inference (yoloz.slicing) on each test image at its full resolution: tiles of `size`
# original pixels sharing `overlap` of their side, each letterboxed to img_size, plus the whole
# image (`full`), merged by class-aware NMS at `merge_iou` (null: iou_thres); `drop_cut` drops
# a tile's boxes that touch its edges inside the image. Turned on by
#   yoloz-test ckpt=best.ckpt slice=true slice.size=640 slice.overlap=0.2
slice:
  enabled: false
  size: 640
  overlap: 0.2
  full: true
  merge_iou: null
  agnostic: false
  drop_cut: true

paths:
  runs_dir: runs/test
  output_dir: ${hydra:runtime.output_dir}
