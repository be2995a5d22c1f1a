# @package _global_
# Section IV of the paper: the grid of Fig 4 plus our robustness axes. A plain run uses the
# defaults above; `-m` sweeps the grid below, and eaip-report aggregates it.
hydra:
  sweeper:
    params:
      model: ip,eaip
      data.observe: full,partial
      model.obs_space: position,forcing
      data.noise_std: 0.0,3.0
