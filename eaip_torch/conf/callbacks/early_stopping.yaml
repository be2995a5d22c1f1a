# Stop when the held-out loss has not improved for `patience` epochs
early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: val_loss
  mode: min
  patience: 3
  min_delta: 0.0
