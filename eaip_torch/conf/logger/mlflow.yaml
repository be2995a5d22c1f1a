# MLflow (pip install "eaip_torch[mlflow]"); a local file store by default, or a server:
#   logger=mlflow logger.mlflow.tracking_uri=http://<host>:5000
mlflow:
  _target_: lightning.pytorch.loggers.MLFlowLogger
  experiment_name: eaip_torch
  run_name: null
  tracking_uri: file:${paths.output_dir}/mlruns
