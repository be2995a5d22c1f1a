# eaip_torch: one Hydra config, one group per concern (the lightning-hydra-template layout):
#   data, model, trainer (closed_form | lightning), logger and callbacks (trainer=lightning),
#   paths (where runs write), experiment, hydra/launcher.
#   eaip-train                          one run: EaIP on the toy data
#   eaip-train model=ip data.observe=partial
#   eaip-train -m experiment=paper_toy  the paper's Section IV grid
#   eaip-train --config-dir my_conf model=mine   a group option of your own (my_conf/model/mine.yaml)
defaults:
  - paths: default
  - data: toy
  - model: eaip
  - trainer: closed_form
  - logger: csv           # used by trainer=lightning only; ~logger for none
  - callbacks: default    # used by trainer=lightning only
  - _self_
  # after _self_, so an experiment overrides the values above
  - experiment: null      # paper_toy: the Section IV grid for -m; paper_baxter: Section V
  - override hydra/launcher: basic
  - override hydra/sweeper: checked   # a sweep with a failed job exits 1 and lists them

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
                       hydra.launcher.timeout_min, eval.figures, paths.output_root]
  run:
    dir: ${paths.run_dir}
  sweep:
    dir: ${paths.sweep_dir}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
