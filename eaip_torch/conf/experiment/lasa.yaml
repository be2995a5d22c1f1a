# @package _global_
# Real human demonstrations (LASA handwriting): leave-one-out over all 30 shapes x 7
# demonstrations, the first 20/40/60/80% of the held-out one observed (x and y), the 1000
# samples subsampled x4; then the same at real timing (100 Hz, speeds differ): x and y observed
# (task.real_rate_hz), and x observed, y predicted (task.partial_rate_hz). Beside the model: the
# same model given the true phase, the prior mean shifted to the present and, with the [bench]
# extra, movement_primitives' ProMP given the true phase.
#   eaip-train experiment=lasa
#   eaip-train experiment=lasa data.shapes=[Sshape,WShape] data.observed_fraction=0.4
#   eaip-train -m experiment=lasa model.noise_var=0.01,0.1,0.3 && eaip-report <sweep>
# The study writes lasa_rows.csv (one row per prediction), lasa_summary.json, lasa_table.md and
# lasa_{full,full_real,partial}.png; eaip-report puts the table of every job into results.md.
defaults:
  - override /data: lasa
  - override /model: ip

data:
  shapes: all                               # the 30 shapes, both groups
  observed_fraction: [0.2, 0.4, 0.6, 0.8]

eval:
  observed_lengths: [25, 50, 100, 150]   # raw frames of test_demo (250 at subsample 4)
  main_length: 100                       # 40% of 250

task:
  _target_: eaip_torch.data.lasa.run_lasa_task
  real_rate_hz: 100.0        # x and y observed, resampled at this rate (real timing); null: skip
  partial_rate_hz: 100.0     # x observed, y predicted, resampled at this rate; null: skip
