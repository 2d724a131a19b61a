# The synthetic cone dataset (generated once into the cache directory, keyed by its options).
_target_: yoloz.data.datamodule.YoloDataModule
data: synthetic
synthetic:
  num_images: 400  # split 65:15:20 into train/val/test
  width: 640
  height: 384
  seed: 0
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
