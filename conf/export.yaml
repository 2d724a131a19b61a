# yoloz-export: write a trained checkpoint (its fused EMA weights) or an untrained preset in a
# runtime format, with metadata.yaml beside it, and check the runtime against PyTorch.
#   yoloz-export ckpt=runs/train/<run>/best.ckpt                       # ONNX, beside the ckpt
#   yoloz-export ckpt=best.ckpt format=openvino img_size=640
#   yoloz-export ckpt=best.ckpt format=onnx int8=true calib=path/to/data.yaml
#   yoloz-export model=yoloz_s format=onnx dynamic=false   # random weights, 1x3x640x640 input
# The export folder (out=...) holds the format's model file (model.onnx, model.xml + model.bin,
# ...) and metadata.yaml; run it with yoloz-test/yoloz-detect backend=... or
# yoloz.Predictor(folder).
# A checkpoint's export goes beside it (or to out=): the command makes no run folder of its own
# (no runs/export/<date> with Hydra's .hydra/ and export.log), only a preset's export folder.
defaults:
  - hydra: default
  # model=PRESET composes conf/model/<preset>.yaml (model.levels=... etc. override it).
  - model: null
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: .
  output_subdir: null

task_name: export
# Plugin modules to import before anything is built (a team's own backbones, necks, heads
# registered with @NECKS.register(...), export formats with register_format(...)), e.g.
# plugins=[mylab.fmt]; installed plugins with a yoloz.plugins entry point need no entry here
# (docs/architecture.md, "Plugins").
plugins: []
ckpt: null
# model=PRESET (conf/model) instead of ckpt: untrained weights, for benchmarking runtimes.
num_classes: null  # of a preset (default 4, the cones')

# A row of yoloz.export.formats.FORMATS: onnx, torchscript, openvino, tensorrt (CUDA device with
# TensorRT installed) or a plugin's; what each offers (half, int8, dynamic) is on its row.
format: onnx
# Input long side (square), or [height, width]; null: the checkpoint's training size (640).
img_size: null
batch: 1
# Batch, height and width symbolic, so the export letterboxes as the checkpoint does and gives
# its detections. null: dynamic, except with nms=true (a fixed batch). false: a fixed
# batch x 3 x img_size x img_size input; every image is letterboxed into that square, and
# detections drift from the checkpoint's (see the README's Export section).
dynamic: null
# fp16, as the format's row says (traced on device=cuda, or fp16 weights as openvino stores).
half: false
# onnxslim on the ONNX graph.
simplify: false
# NMS in the graph: output [batch, max_det, 6] (x1, y1, x2, y2, score, class; zero rows after the
# last) for a runtime of your own, at these detection settings. yoloz-test/yoloz-detect take the
# default nms=false export (decoded [B, N, 5 + nc]) and run yoloz's NMS. A fixed shape.
nms: false
conf_thres: 0.25
iou_thres: 0.45
max_det: 300
# Static int8 post-training quantisation (the formats with a quantiser: onnx, openvino),
# calibrated on calib's train images: a data.yaml, an image folder, or synthetic (the cones).
int8: false
calib: null
calib_images: 100
# Where the model is traced: cpu, or cuda for half and TensorRT.
device: cpu
# Compare the runtime's outputs with PyTorch's on a few images after export.
check: true
# The export folder; null: <ckpt folder>/<ckpt stem>_<format>[_int8], or paths.preset_dir for a
# preset. An existing export is kept unless overwrite=true.
out: null
overwrite: false

paths:
  runs_dir: runs/export
  # The export folder of a preset without out=: one per command.
  preset_dir: ${paths.runs_dir}/${now:%Y-%m-%d}_${now:%H-%M-%S}
