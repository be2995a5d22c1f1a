# @package _global_
# Real human demonstrations (LASA handwriting): leave-one-out over 5 shapes x 7 demonstrations,
# the first 40% of the held-out one observed (x and y), the 1000 samples subsampled x4; then the
# same with x observed and y predicted, at real timing (task.partial_rate_hz, Hz).
#   eaip-train experiment=lasa
#   eaip-train experiment=lasa model.noise_var=0.1
#   eaip-train -m experiment=lasa model.noise_var=0.01,0.1,0.3 && eaip-report <sweep>
# The study writes lasa_rows.csv, lasa_summary.json, lasa_table.md and lasa_{full,partial}.png;
# eaip-report puts the per-shape table of every job of a sweep into results.md.
defaults:
  - override /data: lasa
  - override /model: ip

eval:
  observed_lengths: [25, 50, 100, 150]   # raw frames of test_demo (250 at subsample 4)
  main_length: 100                       # 40% of 250

task:
  _target_: eaip_torch.data.lasa.run_lasa_task
  partial_rate_hz: 100.0     # x observed, y predicted, resampled at this rate; null: skip
