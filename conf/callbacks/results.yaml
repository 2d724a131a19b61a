# results.csv (one row per epoch: mean train losses, val losses, P, R, mAP, mAP by size, lr),
# results.png (its curves, redrawn after every epoch) and one printed line per epoch.
results:
  _target_: yoloz.callbacks.ResultsCallback
  dirpath: ${paths.output_dir}
  plot: true
  verbose: true
