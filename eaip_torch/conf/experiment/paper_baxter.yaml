# @package _global_
# Section V of the paper: Baxter covers an object with a bag in tandem with a partner.
#   eaip-train data=baxter experiment=paper_baxter
#   eaip-train experiment=paper_baxter data.robot_space=pose
#   eaip-train -m experiment=paper_baxter        # the grid below
# The task evaluation (leave-one-out over the 15 demonstrations plus the novel 1.00 m object,
# IP and EaIP side by side, FK pose metrics, covering success, peak heights; Fig 6 and 7)
# runs after the generic metrics and writes task_*.csv/json, peak_table.txt and PNGs.
defaults:
  - override /data: baxter

eval:
  observed_lengths: [25, 50, 75, 100]   # raw partner frames; the shortest demo has 120
  main_length: 50                       # 1.5 s at 30 Hz, as in the paper
  # Joint-space via-points every test prediction at main_length is also conditioned on (see
  # conf/experiment/paper_toy.yaml for the entry format; dofs default to the robot's), e.g.
  # the true robot joints half way and at the end of each test movement:
  #   eaip-train experiment=paper_baxter 'eval.via_points=[{step:150,values:truth},{step:-1,values:truth}]'
  via_points: []

task:
  _target_: eaip_torch.baxter.task.run_baxter_task
  n_observed: 50             # raw partner frames observed (1.5 s at 30 Hz), as in the paper
  models: [ip, eaip]
  leave_one_out: true
  clamp: false               # true: clamp predicted joint positions into the limits (warns)
  min_clearance: 0.02        # m the gripper must stay above the top over the footprint
  end_tolerance: 0.02        # m the final height may lie above the top
  gripper_via:               # task-space via-point (null: none): every joint-space prediction is
                             # also conditioned so the gripper passes a point (iterated FK
                             # linearisation); via_* columns, gripper_via.txt, fig_gripper_via.png
    step: -1                 # step of the predicted trajectory; -1: the end of the motion
    offset: [0.0, 0.05, 0.0] # m (base frame) from the prediction's own gripper position there:
                             # 5 cm further along the sweep, past the object's far edge
    position: null           # or an absolute target [x, y, z] (base frame, m) for every prediction
    noise_std: 1.0e-5        # m: how tightly the target is held
    tolerance: 0.01          # m: counts as hit within this
    max_iterations: 20

hydra:
  sweeper:
    params:
      model: ip,eaip
      data.robot_space: joints,pose
      data.noise_std: 0.0,0.015
