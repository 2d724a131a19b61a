# best.ckpt: the best val mAP@0.5 so far; also (re)writes last.ckpt after every validation.
model_checkpoint:
  _target_: yoloz.callbacks.RunCheckpoint
  dirpath: ${paths.output_dir}
  filename: best
  monitor: val/map50
  mode: max
  save_top_k: 1
  save_last: true
  auto_insert_metric_name: false
  enable_version_counter: false
  save_on_train_epoch_end: false
