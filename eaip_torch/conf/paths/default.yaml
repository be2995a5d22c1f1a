# Where runs write. Relative paths are relative to the folder the command runs in, so
# `eaip-train` from an empty folder writes outputs/ there.
#   eaip-train paths.output_root=/scratch/$USER/eaip
output_root: outputs
run_dir: ${paths.output_root}/runs/${now:%Y-%m-%d_%H-%M-%S}
sweep_dir: ${paths.output_root}/multirun/${now:%Y-%m-%d_%H-%M-%S}
# this job's own folder (hydra.run.dir, or the job's subfolder of a sweep)
output_dir: ${hydra:runtime.output_dir}
