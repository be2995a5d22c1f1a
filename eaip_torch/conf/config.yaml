# eaip_torch: one Hydra config, groups per concern (data, model, experiment, hydra/launcher).
#   python scripts/train.py                         one run: EaIP on the toy data
#   python scripts/train.py model=ip data.observe=partial
#   python scripts/train.py -m experiment=paper_toy the paper's Section IV grid
defaults:
  - data: toy
  - model: eaip
  - trainer: closed_form
  - _self_
  # after _self_, so an experiment overrides the values above
  - experiment: null      # paper_toy: the Section IV grid for -m; paper_baxter: Section V
  - override hydra/launcher: basic

seed: 0

eval:
  # observed lengths of Fig 4, in camera frames of the partner
  observed_lengths: [25, 50, 100, 150, 200, 300]
  # the observed length of the headline numbers, Fig 3 and the novel-object study
  main_length: 100
  figures: true

hydra:
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [hydra.sweep.dir, hydra.run.dir, hydra/launcher, hydra.launcher.n_jobs,
                       hydra.launcher.timeout_min, eval.figures]
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
