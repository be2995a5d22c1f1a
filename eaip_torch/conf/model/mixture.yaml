# A mixture of Interaction Primitives, one per skill (eaip_torch.mixture). observed_dofs come
# from the data config; every other key below the mixture's own is the single model's.
_target_: eaip_torch.MixtureIP
n_components: auto       # auto (held-out prediction of the rest, 1 ... max_components) | an int
model: ip                # ip | eaip: the kind of each component
seed: 0                  # the k-means++ starts of the grouping
max_components: 4
auto_observed: 0.2       # the fraction of each held-out demonstration that "auto" observes
n_basis: 20
alpha_y: 25.0
width_scale: 1.0
derivative: savgol
noise_var: auto
cov_reg: 0.0
phase_features: displacement
phase_refine: 0.25
