# The Baxter covering task of Section V (eaip_torch.data.baxter): a synthetic stand-in for the
# NAIST recordings. DoFs: the partner's two hands (6, observed), then the robot's left arm.
_target_: eaip_torch.data.baxter.baxter_experiment_data
n_per_object: 5            # training demonstrations per object (the paper: 5)
objects: {stool: 0.75, chair: 0.80, cabinet: 0.90}   # height above the floor, m
novel: {raised_cabinet: 1.00}                        # never trained on
n_novel_per_object: 5
n_test_per_object: 1       # held-out "new partner" demonstrations for the generic metrics
length: 200                # common length T the demonstrations are time-scaled to
noise_std: 0.015           # Kinect-like tracking noise on the hands, m
duration: [4.0, 6.0]       # raw duration range, s, at 30 Hz
robot_space: joints        # joints: 7 joint angles | pose: gripper position + quaternion xyz
seed: ${seed}
progress: true
