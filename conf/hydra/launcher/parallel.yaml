# Several jobs at once on this machine with joblib (`pip install -e ".[sweeps]"`):
#   yoloz-train -m hydra/launcher=parallel model=yolov5_n,yoloz_n experiment=quickstart_cpu
# How many fit: each job takes `workers` loader processes plus its main process and a copy of
# the model, batch and loader memory, so n_jobs x (workers + 1) should not exceed the CPU cores
# (on the CPU also give trainer threads: OMP_NUM_THREADS=cores/n_jobs), and on one GPU
# n_jobs x the memory of one job must fit it (yoloz_s at 640, batch 16, mixed precision: about
# 5 GB). Loader workers start by fork inside the job processes (yoloz.cli.common).
# `hydra/launcher=joblib` (the plugin's config: as many jobs as cores) works as well.
defaults:
  - joblib
  - _self_

n_jobs: 2
