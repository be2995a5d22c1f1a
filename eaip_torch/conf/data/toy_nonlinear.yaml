# A toy variant where e = (height, width) relates nonlinearly to the motion: the peak is
# h + 15 + 200 tanh(h w / 20000) (eaip_torch.data.toy_nonlinear). For the learned likelihood:
#   eaip-train data=toy_nonlinear +model.env_likelihood._target_=eaip_torch.MLPEnvironmentLikelihood model.env_iterations=5
_target_: eaip_torch.data.toy_nonlinear.toy_nonlinear_experiment_data
observe: partial
n_train_per_object: 4
n_test_per_object: 2
length: 500
noise_std: 0.0
seed: ${seed}
n_novel_per_object: 3
