# Any YOLO-format dataset: `data=yolo data.path=/data/cones/data.yaml`
# (yoloz-train also accepts `data=/data/cones/data.yaml` directly).
_target_: yoloz.data.datamodule.YoloDataModule
path: ???  # the data.yaml
img_size: ${oc.select:img_size,640}
batch_size: ${oc.select:batch_size,16}
num_workers: ${oc.select:workers,2}
hyp: ${oc.select:hyp,null}
rect_val: true
# Train and evaluate every class as one (YOLOv5's --single-cls): class ids become 0 and the
# names one name, "cone" for cone classes, else "object" (the class subset then is none).
single_cls: false
cache_images: false  # false, ram or disk (resized train images; disk: in yoloz's cache dir)
reduced_decode: false  # decode large train JPEGs at 1/2, 1/4 or 1/8 size (faster; README)
pin_memory: true
persistent_workers: true
seed: ${oc.select:seed,0}
