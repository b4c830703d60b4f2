<?xml version="1.0"?>
<!-- paper-arm: six-axis industrial arm with ABB IRB 4600-60/2.05 kinematics (reach 2.05 m).
     Kinematics, joint ranges and axis speeds from ABB's IRB 4600 product specification / datasheet, as
     encoded in ros-industrial/abb abb_irb4600_support/urdf/irb4600_60_205_macro.xacro:
     joint 1 at z 0.495, joint 2 at x 0.175, upper arm 0.9, elbow offset 0.175, forearm 0.96, flange 0.135 (m).
     tool0 = flange frame with z out of the flange (Ry(pi/2) from link_6, as in ROS-Industrial).
     INERTIALS ARE ESTIMATES, NOT ABB DATA: links as solid boxes/cylinders of the masses below, chosen
     light enough for the 400 N*m joint torque limit of the velocity-sinking paper (a real IRB 4600 weighs
     425 kg and has far stronger gearboxes). No meshes: dynamics only. Limits repeat profiles/paper-arm.yaml. -->
<robot name="paper_arm">
  <link name="base_link"/>
  <link name="link_1">
    <!-- ESTIMATE: rotating base / shoulder housing: 60.0 kg solid box 0.5 x 0.4 x 0.4 m -->
    <inertial>
      <origin xyz="0.05 0 -0.1" rpy="0 0 0"/>
      <mass value="60.0"/>
      <inertia ixx="1.6" ixy="0" ixz="0" iyy="2.05" iyz="0" izz="2.05"/>
    </inertial>
  </link>
  <link name="link_2">
    <!-- ESTIMATE: upper arm, 0.9 m hollow casting: 15.0 kg solid box 0.18 x 0.16 x 1.0 m -->
    <inertial>
      <origin xyz="0 0 0.45" rpy="0 0 0"/>
      <mass value="15.0"/>
      <inertia ixx="1.282" ixy="0" ixz="0" iyy="1.2905" iyz="0" izz="0.0725"/>
    </inertial>
  </link>
  <link name="link_3">
    <!-- ESTIMATE: elbow housing with the axis 4-6 motors: 12.0 kg solid box 0.3 x 0.26 x 0.3 m -->
    <inertial>
      <origin xyz="0 0 0.12" rpy="0 0 0"/>
      <mass value="12.0"/>
      <inertia ixx="0.1576" ixy="0" ixz="0" iyy="0.18" iyz="0" izz="0.1576"/>
    </inertial>
  </link>
  <link name="link_4">
    <!-- ESTIMATE: forearm tube: 6.0 kg solid cylinder r 0.08 m, L 0.8 m along x -->
    <inertial>
      <origin xyz="0.45 0 0" rpy="0 0 0"/>
      <mass value="6.0"/>
      <inertia ixx="0.0192" ixy="0" ixz="0" iyy="0.3296" iyz="0" izz="0.3296"/>
    </inertial>
  </link>
  <link name="link_5">
    <!-- ESTIMATE: wrist: 3.0 kg solid box 0.16 x 0.14 x 0.14 m -->
    <inertial>
      <origin xyz="0.03 0 0" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.0098" ixy="0" ixz="0" iyy="0.0113" iyz="0" izz="0.0113"/>
    </inertial>
  </link>
  <link name="link_6">
    <!-- ESTIMATE: tool flange: 0.5 kg solid cylinder r 0.06 m, L 0.03 m along x -->
    <inertial>
      <origin xyz="-0.015 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0009" ixy="0" ixz="0" iyy="0.0004875" iyz="0" izz="0.0004875"/>
    </inertial>
  </link>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0.495" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592654" upper="3.141592654" velocity="3.054326191" effort="400"/>
  </joint>
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0.175 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796327" upper="2.617993878" velocity="3.054326191" effort="400"/>
  </joint>
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0 0 0.9" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.141592654" upper="1.308996939" velocity="3.054326191" effort="400"/>
  </joint>
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0 0 0.175" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-6.981317008" upper="6.981317008" velocity="4.36332313" effort="400"/>
  </joint>
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0.96 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.181661565" upper="2.094395102" velocity="4.36332313" effort="400"/>
  </joint>
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0.135 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-6.981317008" upper="6.981317008" velocity="6.283185307" effort="400"/>
  </joint>
  <link name="tool0"/>
  <joint name="joint_6-tool0" type="fixed">
    <parent link="link_6"/>
    <child link="tool0"/>
    <origin xyz="0 0 0" rpy="0 1.570796327 0"/>
  </joint>
</robot>
