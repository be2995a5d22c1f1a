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
  help:
    app_name: eaip-train
    # `eaip-train --help`: the groups with an example each, then the composed config
    template: |
      eaip-train: fit an IP or EaIP, evaluate it, and write its checkpoint, metrics and figures
      into a run folder (outputs/runs/<date>; a sweep's jobs into outputs/multirun/<date>/<job>).

        eaip-train [group=option ...] [key=value ...]   one run
        eaip-train -m key=a,b [key=c,d ...]             a sweep: one job per combination
        eaip-train --cfg job [overrides]                print the config a run would use

      == Config groups (group=option) ==
      $APP_CONFIG_GROUPS
      hydra/launcher: basic, parallel, slurm (and the plugins' joblib, submitit_local, submitit_slurm)

      == One example each ==
        data            eaip-train data=toy_nonlinear         (data=npz data.path=my_demos.npz)
        model           eaip-train model=ip data.observe=partial
        trainer         eaip-train trainer=lightning trainer.max_epochs=20
        learner         eaip-train trainer=lightning learner.objective=mse learner.folds=loo
                        (the learner.* keys of trainer=lightning: learn, objective, folds, lr, resume)
        logger          eaip-train trainer=lightning logger=tensorboard   (~logger for none)
        callbacks       eaip-train trainer=lightning callbacks=early_stopping
        paths           eaip-train paths.output_root=/scratch/eaip
        experiment      eaip-train -m experiment=paper_toy     (the paper's Section IV grid)
        hydra/launcher  eaip-train -m hydra/launcher=parallel hydra.launcher.n_jobs=4 model=ip,eaip
        your own group  eaip-train --config-dir my_conf model=mine   (my_conf/model/mine.yaml)

      Exit status: 0 when every run or job finished; 2 for a bad config value (nothing runs);
      1 for a sweep with a failed job (each failed job's error.txt says why, and the sweep lists
      them at its end; a job that cannot be composed is reported and the others still run).
      Then: eaip-evaluate checkpoint=<run folder>/model.pt, eaip-report outputs/multirun/<date>.

      == Config (override any key: key=value; add one: +key=value) ==
      $CONFIG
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
    # the job's number and overrides, "/" replaced and long lists shortened (runner.job_dirname)
    subdir: ${hydra.job.num}_${eaip_job_dirname:${hydra.job.override_dirname}}
