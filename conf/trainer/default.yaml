# Lightning Trainer on whatever accelerator is present (one device).
_target_: lightning.pytorch.Trainer
accelerator: auto
devices: 1
num_nodes: 1
strategy: auto
max_epochs: 300
precision: ${yoloz.on_gpu:16-mixed,32-true}
sync_batchnorm: false
log_every_n_steps: 10
check_val_every_n_epoch: 1
num_sanity_val_steps: 0
# Deterministic algorithms (torch.use_deterministic_algorithms): on the CPU a seed then gives
# bit-identical runs at no measured cost (the loss's scatter-add backward would otherwise add
# in parallel, in a varying order); on a GPU off, as YOLOv5's cudnn.benchmark default (true
# or "warn" there: README, Training -> Determinism).
deterministic: ${yoloz.on_gpu:false,true}
benchmark: ${yoloz.on_gpu:true,false}
enable_progress_bar: true
enable_model_summary: true
fast_dev_run: false
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
