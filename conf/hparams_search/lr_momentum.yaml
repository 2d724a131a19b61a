# @package _global_
# Grid over the optimiser's main knobs with Hydra's basic sweeper:
#   yoloz-train hparams_search=lr_momentum
# One run folder per job under runs/train/multirun/<date>_<time>/<job>; compare them with
#   yoloz-report runs/train/multirun/<date>_<time> --label-key tags
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      hyp.lr0: 0.005,0.01,0.02
      hyp.momentum: 0.9,0.937
