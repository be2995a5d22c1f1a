# Lightning's CSV logger (no extra dependency): <run dir>/lightning_logs/version_*/metrics.csv
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: lightning_logs
