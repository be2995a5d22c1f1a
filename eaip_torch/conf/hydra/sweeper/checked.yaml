# eaip-train's sweeper: Hydra's basic sweeper that composes every job before any runs (a job
# that cannot be composed is reported on its own, the others still run) and counts the failed
# jobs, so that a sweep with a failed job exits with status 1 and lists them
# (hydra_plugins/eaip_torch_sweeper). hydra/sweeper=basic is Hydra's own.
_target_: hydra_plugins.eaip_torch_sweeper.CheckedSweeper
max_batch_size: null
params: null
