# submitit's local executor (`pip install -e ".[sweeps]"`): every sweep job is a process of its
# own on this machine, started and watched by submitit as on a cluster, so a SLURM sweep can be
# tried here first (`hydra/launcher=slurm` is the same on the cluster):
#   yoloz-train -m hydra/launcher=slurm_local model=yolov5_n,yoloz_n experiment=quickstart_cpu
# One task per job; a job trains on the devices its trainer names (trainer=ddp spawns its own
# processes). Logs go to <sweep folder>/.submitit/<job id>.
defaults:
  - submitit_local
  - _self_

tasks_per_node: 1
gpus_per_node: 0
cpus_per_task: 2
timeout_min: 2880
