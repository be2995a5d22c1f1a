<?xml version="1.0"?>
<!--
  Kinematic description of Baxter's left arm, from base to the gripper endpoint.

  Only what forward kinematics needs: frames and joints, no meshes, no inertials.
  Joint origins, position limits and velocity limits follow Rethink Robotics' public
  description of Baxter. The effort limits are there because the URDF format requires the
  attribute on a <limit>; eaip_torch does not use them.
  Every revolute joint turns about the z axis of its own frame.
  The base frame sits about 0.93 m above the floor (eaip_torch.kinematics.BASE_HEIGHT).
-->
<robot name="baxter_left_arm">
  <link name="base"/>
  <link name="torso"/>
  <link name="left_arm_mount"/>
  <link name="left_upper_shoulder"/>
  <link name="left_lower_shoulder"/>
  <link name="left_upper_elbow"/>
  <link name="left_lower_elbow"/>
  <link name="left_upper_forearm"/>
  <link name="left_lower_forearm"/>
  <link name="left_wrist"/>
  <link name="left_hand"/>
  <link name="left_gripper_base"/>
  <link name="left_gripper"/>

  <joint name="torso_t0" type="fixed">
    <parent link="base"/>
    <child link="torso"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <joint name="left_torso_arm_mount" type="fixed">
    <parent link="torso"/>
    <child link="left_arm_mount"/>
    <origin xyz="0.024645 0.219645 0.118588" rpy="0 0 0.7854"/>
  </joint>

  <joint name="left_s0" type="revolute">
    <parent link="left_arm_mount"/>
    <child link="left_upper_shoulder"/>
    <origin xyz="0.055695 0 0.011038" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.70168" upper="1.70168" velocity="1.5" effort="50.0"/>
  </joint>

  <joint name="left_s1" type="revolute">
    <parent link="left_upper_shoulder"/>
    <child link="left_lower_shoulder"/>
    <origin xyz="0.069 0 0.27035" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.147" upper="1.047" velocity="1.5" effort="50.0"/>
  </joint>

  <joint name="left_e0" type="revolute">
    <parent link="left_lower_shoulder"/>
    <child link="left_upper_elbow"/>
    <origin xyz="0.102 0 0" rpy="1.5707963267948966 0 1.5707963267948966"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.05418" upper="3.05418" velocity="1.5" effort="50.0"/>
  </joint>

  <joint name="left_e1" type="revolute">
    <parent link="left_upper_elbow"/>
    <child link="left_lower_elbow"/>
    <origin xyz="0.069 0 0.26242" rpy="-1.5707963267948966 -1.5707963267948966 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.05" upper="2.618" velocity="1.5" effort="50.0"/>
  </joint>

  <joint name="left_w0" type="revolute">
    <parent link="left_lower_elbow"/>
    <child link="left_upper_forearm"/>
    <origin xyz="0.10359 0 0" rpy="1.5707963267948966 0 1.5707963267948966"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.059" upper="3.059" velocity="4.0" effort="15.0"/>
  </joint>

  <joint name="left_w1" type="revolute">
    <parent link="left_upper_forearm"/>
    <child link="left_lower_forearm"/>
    <origin xyz="0.01 0 0.2707" rpy="-1.5707963267948966 -1.5707963267948966 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.5708" upper="2.094" velocity="4.0" effort="15.0"/>
  </joint>

  <joint name="left_w2" type="revolute">
    <parent link="left_lower_forearm"/>
    <child link="left_wrist"/>
    <origin xyz="0.115975 0 0" rpy="1.5707963267948966 0 1.5707963267948966"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.059" upper="3.059" velocity="4.0" effort="15.0"/>
  </joint>

  <joint name="left_hand" type="fixed">
    <parent link="left_wrist"/>
    <child link="left_hand"/>
    <origin xyz="0 0 0.11355" rpy="0 0 0"/>
  </joint>

  <joint name="left_gripper_base" type="fixed">
    <parent link="left_hand"/>
    <child link="left_gripper_base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <joint name="left_endpoint" type="fixed">
    <parent link="left_gripper_base"/>
    <child link="left_gripper"/>
    <origin xyz="0 0 0.025" rpy="0 0 0"/>
  </joint>
</robot>
