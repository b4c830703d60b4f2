# Universal Robots UR10 (CB3). Units: rad, rad/s, rad/s², N·m, s, m. Schema: profiles/README.md.
#
# Sources
#   Kinematics (standard DH d1 0.1273, a2 -0.612, a3 -0.5723, d4 0.163941, d5 0.1157, d6 0.0922 m), link masses
#   (7.1, 12.7, 4.27, 2.0, 2.0, 0.365 kg) and centres of mass: Universal Robots, "DH Parameters for calculations
#   of kinematics and dynamics",
#   https://www.universal-robots.com/articles/ur/application-installation/dh-parameters-for-calculations-of-kinematics-and-dynamics/
#   cross-checked with ros-industrial/universal_robot ur_description/config/ur10/physical_parameters.yaml.
#   Inertia tensors: solid-cylinder estimates (UR publishes none for the CB3 UR10), see ur10.urdf.
#   Velocity limits: UR10 CB3 datasheet / user manual: base and shoulder 120°/s, all other joints 180°/s.
#   Torque limits: ur_description/config/ur10/joint_limits.yaml (after UR's "Max. joint torques" article):
#   330, 330, 150, 56, 56, 56 N·m. (The wrists are 56 N·m there, not 54.)
#
# Position limits: the UR10 allows ±2π (±360°) on every joint. We keep ±2π except the elbow, limited to ±π
#   like ur_description: beyond ±π the upper arm collides with the forearm, and the ±π range keeps every
#   configuration reachable without wrapping.
#
# Acceleration limits (UR publishes none; chosen here): for the unloaded arm stretched horizontally the
#   torque headroom over the gravity load divided by the joint-space inertia is about 26 (base), 17 (shoulder)
#   and 45 rad/s² (elbow) for this model; we take roughly half (12, 8, 20) to leave room for payload, friction
#   and model error -- with a 10 kg payload at full reach the torque limit, not these numbers, is what binds,
#   and the planner enforces torques separately. The wrists' link inertias are too small for a meaningful
#   torque bound; 25 rad/s² brings a 180°/s wrist to full speed in 0.13 s, a typical servo tuning.
#
# Friction: not modelled (coulomb_friction / viscous_friction omitted = 0): no published values.
#
# Drives: 19-bit (524288 counts/rev) motor encoders behind 101:1 strain-wave gears; ±2π at the joint is
#   ±52.96e6 counts, well inside int32. Directions/offsets are those of this (simulated) installation.
name: ur10
description: Universal Robots UR10 (CB3), 1.3 m reach, 10 kg payload; UR's published DH + dynamics
urdf: ur10.urdf
tool_frame: tool0
servo_period: 0.004
# elbow-up working pose, tool pointing down; the default IK seed for Cartesian paths
home: [0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0]
# tool z along base -z, tool x along base +y (the tool0 orientation at `home`)
tool_orientation: [0.7071067811865476, 0.7071067811865476, 0.0, 0.0]
bus: {interface: virtual, channel: vsgate, bitrate: 1000000}
streaming:
  start_tolerance: 0.01          # rad
  following_error_window: 0.1    # rad at the joint
  heartbeat_period: 0.1          # s
  heartbeat_timeout: 0.5         # s
  max_bus_load: 0.7              # fraction
joints:
  - name: shoulder_pan_joint
    position: [-6.283185307179586, 6.283185307179586]
    velocity: 2.0943951023931953    # 120°/s
    acceleration: 12.0
    torque: 330.0
    drive: {node_id: 1, counts_per_rev: 524288, gear_ratio: 101.0, direction: 1, zero_offset: 0}
  - name: shoulder_lift_joint
    position: [-6.283185307179586, 6.283185307179586]
    velocity: 2.0943951023931953    # 120°/s
    acceleration: 8.0
    torque: 330.0
    drive: {node_id: 2, counts_per_rev: 524288, gear_ratio: 101.0, direction: -1, zero_offset: 1200}
  - name: elbow_joint
    position: [-3.141592653589793, 3.141592653589793]
    velocity: 3.141592653589793     # 180°/s
    acceleration: 20.0
    torque: 150.0
    drive: {node_id: 3, counts_per_rev: 524288, gear_ratio: 101.0, direction: 1, zero_offset: -800}
  - name: wrist_1_joint
    position: [-6.283185307179586, 6.283185307179586]
    velocity: 3.141592653589793     # 180°/s
    acceleration: 25.0
    torque: 56.0
    drive: {node_id: 4, counts_per_rev: 524288, gear_ratio: 101.0, direction: -1, zero_offset: 0}
  - name: wrist_2_joint
    position: [-6.283185307179586, 6.283185307179586]
    velocity: 3.141592653589793     # 180°/s
    acceleration: 25.0
    torque: 56.0
    drive: {node_id: 5, counts_per_rev: 524288, gear_ratio: 101.0, direction: 1, zero_offset: 0}
  - name: wrist_3_joint
    position: [-6.283185307179586, 6.283185307179586]
    velocity: 3.141592653589793     # 180°/s
    acceleration: 25.0
    torque: 56.0
    drive: {node_id: 6, counts_per_rev: 524288, gear_ratio: 101.0, direction: 1, zero_offset: 0}
