# Also overwrites last.ckpt every `ckpt_every_n_steps` optimiser steps, so a run killed
# mid-epoch resumes from a recent step (resume=<run>/last.ckpt or resume=last).
last_checkpoint:
  _target_: yoloz.callbacks.RunCheckpoint
  dirpath: ${paths.output_dir}
  filename: last
  monitor: null
  save_top_k: 1
  every_n_train_steps: ${ckpt_every_n_steps}
  enable_version_counter: false
