# scripts/evaluate.py: re-evaluate a checkpoint. The data come from the run's own config.
checkpoint: null
eval:
  observed_lengths: [25, 50, 100, 150, 200, 300]
  main_length: 100
hydra:
  job:
    chdir: false
  run:
    dir: outputs/eval/${now:%Y-%m-%d_%H-%M-%S}
