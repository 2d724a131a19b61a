# @package _global_
# Optuna (TPE) search over the optimiser and mosaic, maximising `optimized_metric` (the val
# mAP@0.5 of each job's best.ckpt); needs `pip install -e ".[sweeps]"`:
#   yoloz-train hparams_search=optuna_lr model=yoloz_n data=path/to/data.yaml trainer.max_epochs=50
#   yoloz-train hparams_search=optuna_lr hydra.sweeper.n_trials=50 hydra/launcher=parallel
# A failed trial (its error in <sweep folder>/failed.json) counts as failed and the search goes
# on; the best values are in <sweep folder>/optimization_results.yaml.
defaults:
  - override /hydra/sweeper: optuna

optimized_metric: val/map50

hydra:
  mode: MULTIRUN
  sweeper:
    direction: maximize
    study_name: optuna_lr
    storage: null
    n_trials: 20
    n_jobs: 1
    # A failed trial (recorded in failed.json) is told to Optuna as failed and the search goes
    # on, whatever the share of failures (hydra-optuna-sweeper >= 1.3).
    max_failure_rate: 1.0
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${seed}
      n_startup_trials: 5
    params:
      hyp.lr0: tag(log, interval(0.001, 0.05))
      hyp.momentum: interval(0.8, 0.98)
      hyp.weight_decay: tag(log, interval(0.00001, 0.001))
      hyp.mosaic: interval(0.0, 1.0)
