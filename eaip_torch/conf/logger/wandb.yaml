# Weights & Biases (pip install "eaip_torch[wandb]"); offline by default, `wandb sync` later:
#   logger=wandb logger.wandb.offline=false logger.wandb.project=<yours>
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: eaip_torch
  name: null
  offline: true
  save_dir: ${paths.output_dir}
