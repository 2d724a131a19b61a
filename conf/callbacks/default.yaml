# best.ckpt by val mAP@0.5, last.ckpt (each epoch and every `ckpt_every_n_steps` steps),
# the size-binned mAP of validation and test, the per-epoch results.csv / results.png,
# labels.png and the first train_batch*.jpg.
defaults:
  - model_checkpoint
  - last_checkpoint
  - size_binned_map
  - results
  - labels_plot
  - _self_
