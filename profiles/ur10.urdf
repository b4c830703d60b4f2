<?xml version="1.0"?>
<!-- UR10 (CB3), generated from Universal Robots' published parameters:
     "DH Parameters for calculations of kinematics and dynamics"
     https://www.universal-robots.com/articles/ur/application-installation/dh-parameters-for-calculations-of-kinematics-and-dynamics/
     (standard DH d, a, alpha; link masses; centres of mass in the DH link frames), cross-checked against
     ros-industrial/universal_robot ur_description/config/ur10/physical_parameters.yaml (same d1..d6, a2, a3).
     Frames: base_link is DH frame 0 (the UR controller's "base" frame: z up, joint 1 axis);
     link k is attached at joint k before the DH offset of link k, so joint k+1 sits at
     Trans(a_k, 0, d_k) * Rx(alpha_k) in link k, and tool0 is DH frame 6 (the tool flange, z out of the flange).
     Joint angles equal UR controller joint angles (DH theta, zero offsets).
     Inertia tensors are NOT published for the CB3 UR10: they are solid-cylinder estimates about the
     centre of mass using the link radii/lengths of ur_description (radius 0.075 m; wrist 3 0.045 m).
     No meshes: dynamics only. Limits repeat profiles/ur10.yaml (the YAML is authoritative). -->
<robot name="ur10">
  <link name="base_link"/>
  <link name="shoulder_link">
    <!-- DH link 1: mass 7.1 kg, COM [0.021, 0.0, 0.027] m in DH frame 1; cylinder r=0.075 m, L=0.178 m along DH y -->
    <inertial>
      <origin xyz="0.021 -0.027 0.1273" rpy="1.570796327 0 0"/>
      <mass value="7.1"/>
      <inertia ixx="0.02873074167" ixy="0" ixz="0" iyy="0.01996875" iyz="0" izz="0.02873074167"/>
    </inertial>
  </link>
  <link name="upper_arm_link">
    <!-- DH link 2: mass 12.7 kg, COM [0.38, 0.0, 0.158] m in DH frame 2; cylinder r=0.075 m, L=0.612 m along DH x -->
    <inertial>
      <origin xyz="-0.232 0 0.158" rpy="0 0 0"/>
      <mass value="12.7"/>
      <inertia ixx="0.03571875" ixy="0" ixz="0" iyy="0.414251775" iyz="0" izz="0.414251775"/>
    </inertial>
  </link>
  <link name="forearm_link">
    <!-- DH link 3: mass 4.27 kg, COM [0.24, 0.0, 0.068] m in DH frame 3; cylinder r=0.075 m, L=0.5723 m along DH x -->
    <inertial>
      <origin xyz="-0.3323 0 0.068" rpy="0 0 0"/>
      <mass value="4.27"/>
      <inertia ixx="0.012009375" ixy="0" ixz="0" iyy="0.1225498149" iyz="0" izz="0.1225498149"/>
    </inertial>
  </link>
  <link name="wrist_1_link">
    <!-- DH link 4: mass 2.0 kg, COM [0.0, 0.007, 0.018] m in DH frame 4; cylinder r=0.075 m, L=0.12 m along DH z -->
    <inertial>
      <origin xyz="0 -0.018 0.170941" rpy="1.570796327 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.0052125" ixy="0" ixz="0" iyy="0.0052125" iyz="0" izz="0.005625"/>
    </inertial>
  </link>
  <link name="wrist_2_link">
    <!-- DH link 5: mass 2.0 kg, COM [0.0, 0.007, 0.018] m in DH frame 5; cylinder r=0.075 m, L=0.12 m along DH z -->
    <inertial>
      <origin xyz="0 0.018 0.1087" rpy="-1.570796327 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.0052125" ixy="0" ixz="0" iyy="0.0052125" iyz="0" izz="0.005625"/>
    </inertial>
  </link>
  <link name="wrist_3_link">
    <!-- DH link 6: mass 0.365 kg, COM [0.0, 0.0, -0.026] m in DH frame 6; cylinder r=0.045 m, L=0.0305 m along DH z -->
    <inertial>
      <origin xyz="0 0 0.0662" rpy="0 0 0"/>
      <mass value="0.365"/>
      <inertia ixx="0.0002130763542" ixy="0" ixz="0" iyy="0.0002130763542" iyz="0" izz="0.0003695625"/>
    </inertial>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307" upper="6.283185307" velocity="2.0944" effort="330"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.1273" rpy="1.570796327 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307" upper="6.283185307" velocity="2.0944" effort="330"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.612 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592654" upper="3.141592654" velocity="3.1416" effort="150"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.5723 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307" upper="6.283185307" velocity="3.1416" effort="56"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 0 0.163941" rpy="1.570796327 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307" upper="6.283185307" velocity="3.1416" effort="56"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0 0.1157" rpy="-1.570796327 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307" upper="6.283185307" velocity="3.1416" effort="56"/>
  </joint>
  <link name="tool0"/>
  <joint name="wrist_3_link-tool0_fixed_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="tool0"/>
    <origin xyz="0 0 0.0922" rpy="0 0 0"/>
  </joint>
</robot>
