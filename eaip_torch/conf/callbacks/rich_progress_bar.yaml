# A rich progress bar (pip install rich; in eaip_torch[all])
rich_progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
