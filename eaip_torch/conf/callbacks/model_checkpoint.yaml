# last.ckpt every epoch (learner.resume=last continues from it) and the best by val_loss
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  monitor: val_loss
  mode: min
  save_last: true
  save_top_k: 1
  every_n_epochs: 1
