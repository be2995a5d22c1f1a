# Environment-adaptive IP (eqs 15-19). observed_dofs come from the data config.
_target_: eaip_torch.EnvironmentAdaptiveIP
n_basis: 20
alpha_y: 25.0
width_scale: 1.0
derivative: savgol
obs_space: position      # position (default) | forcing (the paper's eqs 10-12)
noise_var: auto          # sigma^2 relative to each DoF's variance: auto (chosen at fit, eaip_torch.noise) | a float
frame_correlation: auto  # kappa >= 1: the frames one independent observation spans (eq 10's n frames count as n / kappa; the band keeps sigma^2): auto (chosen at fit with sigma^2) | 1 (the paper's independent frames) | a float
cov_reg: 0.0             # diagonal shrinkage of Sigma, fraction of each parameter's variance | auto (chosen at fit; slower predictions when > 0)
phase_features: displacement
phase_refine: 0.25       # 0: the paper's DTW t*; >0: refine t* by marginal likelihood
env_ridge: 0.01
env_noise_var: auto      # sigma_e^2: auto (chosen at fit with sigma^2) | loo (the regression's leave-one-out residual) | a float
env_iterations: 1        # >1: iterated linearisation (Gauss-Newton) of a nonlinear p(e|theta)
# a learned likelihood: model.env_likelihood._target_=eaip_torch.MLPEnvironmentLikelihood
