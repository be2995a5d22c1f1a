# @package _global_
# Learn sigma^2, sigma_e^2 and the covariance regulariser (log space) by predicting held-out
# demonstrations from their first frames (eaip_torch.training). `trainer` is instantiated as a
# lightning.Trainer, so any Trainer flag can be set or added from the command line:
#   eaip-train trainer=lightning trainer.max_epochs=20 learner.objective=mse
#   eaip-train trainer=lightning +trainer.gradient_clip_val=1.0 +trainer.max_time=00:00:10:00
#   multi-process: trainer.strategy=ddp trainer.devices=2
# The logger and callbacks groups give the Trainer its loggers and callbacks:
#   logger=tensorboard | mlflow | wandb (or ~logger for none)    callbacks=[default,early_stopping]
trainer:
  _target_: lightning.Trainer
  max_epochs: 10
  accelerator: cpu
  devices: 1
  strategy: auto
  enable_progress_bar: true
  enable_model_summary: false
  log_every_n_steps: 1
  default_root_dir: ${paths.output_dir}

# what is learned and how (eaip_torch.training.fit_hyperparameters)
learner:
  learn: [noise_var, env_noise_var, cov_reg]
  objective: nll          # nll (predictive negative log-likelihood) | mse | pose (Baxter FK loss)
  folds: 5                # k-fold over demonstrations, or loo
  lr: 0.05
  steps_per_epoch: 8
  batch_size: 8
  min_observed: 20
  max_observed: 200
  resume: null            # a checkpoint path, or "last" to continue this run dir's last.ckpt
