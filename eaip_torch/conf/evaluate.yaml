# eaip-evaluate: re-evaluate a checkpoint. The data come from the run's own config.
defaults:
  - paths: default
  - _self_

checkpoint: null
# modules to import before the checkpoint is read, each registering a likelihood class of its
# own (eaip_torch.register_likelihood): imports=[my_pkg.lik]
imports: []
# the most data (MB) a run's config_resolved.json may ask to be rebuilt; a run folder from
# someone else is never trusted further
max_data_mb: 1024
eval:
  observed_lengths: [25, 50, 100, 150, 200, 300]
  main_length: 100
hydra:
  help:
    app_name: eaip-evaluate
    template: |
      eaip-evaluate: evaluate a trained run again from its checkpoint. The data are rebuilt
      from config_resolved.json beside the checkpoint, only by the package's own data builders
      and at most max_data_mb MB of them; metrics.json and metrics.csv go to outputs/eval/<date>.

        eaip-evaluate checkpoint=outputs/runs/<date>/model.pt
        eaip-evaluate checkpoint=outputs/multirun/<date>/<job>/model.pt eval.observed_lengths=[25,50]
        eaip-evaluate checkpoint=... imports=[my_pkg.lik]   a likelihood class of your own: the
                                                            modules that register it are imported
                                                            first (put their folder on PYTHONPATH)
        eaip-evaluate checkpoint=... max_data_mb=4096       a larger recorded data set you trust

      Exit status: 0 when done; 2 for a bad value, a missing or tampered file (nothing runs).

      == Config (override any key: key=value) ==
      $CONFIG
  job:
    chdir: false
  run:
    dir: ${paths.output_root}/eval/${now:%Y-%m-%d_%H-%M-%S}
