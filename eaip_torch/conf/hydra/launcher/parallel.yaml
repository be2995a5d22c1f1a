# Local parallel sweeps through hydra-joblib-launcher, one process per job. (Named parallel, not
# joblib, so it does not shadow the plugin's own joblib schema, which Hydra warns about.)
#   eaip-train -m hydra/launcher=parallel hydra.launcher.n_jobs=2 model=ip,eaip
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2
backend: null
prefer: processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
