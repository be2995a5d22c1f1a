# The 2-D toy study of Section IV (eaip_torch.data.toy).
_target_: eaip_torch.experiment.toy_experiment_data
observe: full            # full: X and Y observed; partial: X only
n_train_per_object: 10
n_test_per_object: 5
length: 500
noise_std: 0.0           # Gaussian tracking noise in px, on every recorded sample
seed: ${seed}
objects: {A: 125.0, B: 215.0, C: 305.0}
novel: {D: 170.0, E: 395.0}
n_novel_per_object: 5
n_val_per_object: 2     # a validation split that sweeps rank by (test stays untouched)
