# eaip-evaluate: re-evaluate a checkpoint. The data come from the run's own config.
defaults:
  - paths: default
  - _self_

checkpoint: null
eval:
  observed_lengths: [25, 50, 100, 150, 200, 300]
  main_length: 100
hydra:
  job:
    chdir: false
  run:
    dir: ${paths.output_root}/eval/${now:%Y-%m-%d_%H-%M-%S}
