# SLURM through submitit (`pip install -e ".[sweeps]"`): one SLURM job per sweep job, each
# running DDP over the GPUs of its node(s): one task per GPU, as Lightning's SLURM environment
# expects. The GPU and node counts follow the trainer, so give them there:
#   yoloz-train -m hydra/launcher=slurm hydra.launcher.partition=gpu \
#     trainer=ddp trainer.devices=4 model=yoloz_s,yoloz_m
# Logs and submission scripts go to <sweep folder>/.submitit/<job id>. The plain plugin config
# (`hydra/launcher=submitit_slurm`, one task and no GPU per job) works as well.
defaults:
  - submitit_slurm
  - _self_

partition: null
account: null
qos: null
nodes: ${trainer.num_nodes}
gpus_per_node: ${trainer.devices}
tasks_per_node: ${trainer.devices}
# Per task (= per GPU): data loader workers plus the main process.
cpus_per_task: 10
# Per node.
mem_gb: 64
# Wall-clock limit of one job, minutes (300 epochs of yoloz_s at 640 on one GPU: about a day).
timeout_min: 2880
# At most this many jobs of the sweep run at once.
array_parallelism: 16
