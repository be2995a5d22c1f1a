# Your own recordings in the NPZ schema of eaip_torch.data.recordings (human (S,T,n_h),
# robot (S,T,n_r), env (S,k), dt, names, durations). The human DoFs are observed.
#   eaip-train data=npz data.path=demos.npz
# Convert ROS bags or CSV folders with eaip_torch.data.read_rosbag / load_csv + save_npz.
_target_: eaip_torch.experiment.npz_experiment_data
path: ???
test_fraction: 0.2       # held out for the generic metrics
seed: ${seed}
rate_hz: 30.0            # camera rate of the observations, frames per second
