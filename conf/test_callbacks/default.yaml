# yoloz-test's callbacks, in order (Hydra `_target_` nodes, as train's conf/callbacks/; the
# values come from the keys of conf/test.yaml):
#   size_binned_map  the results table, results.json's metrics, the plots and the confusion matrix
#   latency          batch-1 latency (timed with the test's NMS; sliced when slice.enabled)
#   test_outputs     predictions.json and metrics.csv
#   test_batch_plot  val_batch{0,1,2}_labels.jpg / _pred.jpg
# Change one with callbacks.latency.when=start, drop one with ~callbacks.latency (size_binned_map
# stays: results.json is built from it), add one with +callbacks.timer._target_=... or
# +callbacks.mine.name=<a callback registered with @CALLBACKS.register(...)>.
size_binned_map:
  _target_: yoloz.callbacks.SizeBinnedMAPCallback
  class_subset: ${class_subset}
  area_edges: ${area_edges}
  plot_dir: ${yoloz.if:${plots},${paths.output_dir},null}
  confusion:
    conf_thres: ${confusion_conf}
    iou_thres: ${confusion_iou}
  metrics: ${metrics}
latency:
  _target_: yoloz.callbacks.LatencyCallback
  when: end  # or start: of the test epoch
  num_images: ${latency.num_images}
  warmup: ${latency.warmup}
  half: ${latency.half}
  channels_last: ${latency.channels_last}
test_outputs:
  _target_: yoloz.callbacks.TestOutputsCallback
  dirpath: ${paths.output_dir}
test_batch_plot:
  _target_: yoloz.callbacks.TestBatchPlot
  dirpath: ${paths.output_dir}
  num_batches: ${yoloz.if:${plots},3,0}
