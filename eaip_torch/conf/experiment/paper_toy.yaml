# @package _global_
# Section IV of the paper: the grid of Fig 4 plus our robustness axes. A plain run uses the
# defaults above; `-m` sweeps the grid below, and eaip-report aggregates it.
eval:
  # Joint-space via-points every test prediction at eval.main_length is also conditioned on
  # (Prediction.condition): metrics.json gets a row of split "via" (DTW with and without them,
  # the hit error and the band ratio there), eaip-report a table, the run via_points.png.
  # Each entry: step (1 ... T-1 of the predicted trajectory, -1 the goal), dofs (indices;
  # default: the DoFs that are not observed), values (one per DoF in its units, or "truth":
  # each test movement's own value there), noise_var (optional, relative; default 1e-6).
  #   eaip-train experiment=paper_toy data.observe=partial \
  #     'eval.via_points=[{step:250,values:truth}]'
  #   eaip-train experiment=paper_toy 'eval.via_points=[{step:-1,dofs:[0,1],values:[900,0]}]'
  via_points: []
hydra:
  sweeper:
    params:
      model: ip,eaip
      data.observe: full,partial
      model.obs_space: position,forcing
      data.noise_std: 0.0,3.0
