# Cluster sweeps through submitit (hydra-submitit-launcher):
#   eaip-train -m hydra/launcher=slurm hydra.launcher.partition=<yours> model=ip,eaip
# Inspect it with: eaip-train --cfg hydra -p hydra.launcher hydra/launcher=slurm
# The same plugin's local executor (CI tests it): hydra/launcher=submitit_local
defaults:
  - submitit_slurm

timeout_min: 60
cpus_per_task: 2
mem_gb: 8
nodes: 1
tasks_per_node: 1
gpus_per_node: null
partition: null
array_parallelism: 64
