# mAP@0.5 overall and by object size (small < 32^2 <= medium < 96^2 <= large px^2) on val/test,
# and the registered metrics of the top-level `metrics:` list beside it.
size_binned_map:
  _target_: yoloz.callbacks.SizeBinnedMAPCallback
  metrics: ${metrics}
