# Learn sigma^2, sigma_e^2 and the covariance regulariser (log space) with Lightning, by
# predicting held-out demonstrations from their first frames (eaip_torch.training).
#   python scripts/train.py trainer=lightning trainer.max_epochs=20 trainer.objective=mse
#   multi-process: trainer.strategy=ddp trainer.devices=2
name: lightning
learn: [noise_var, env_noise_var, cov_reg]
objective: nll          # nll (predictive negative log-likelihood) | mse | pose (Baxter FK loss)
folds: 5                # k-fold over demonstrations, or loo
max_epochs: 10
lr: 0.05
steps_per_epoch: 8
batch_size: 8
min_observed: 20
max_observed: 200
logger: csv             # csv | tensorboard | none
resume: null            # a checkpoint path, or "last" to continue this run dir's last.ckpt
accelerator: cpu
devices: 1
strategy: auto
progress_bar: true
