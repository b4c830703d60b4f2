# paper-arm: a six-axis industrial arm of the class used in the velocity-sinking paper, with the kinematics of
# an ABB IRB 4600-60/2.05 (2.05 m reach). Units: rad, rad/s, rad/s², N·m, s, m. Schema: profiles/README.md.
#
# Sources
#   Kinematics, joint ranges and axis speeds: ABB IRB 4600 product specification / datasheet (IRB 4600-60/2.05),
#   as encoded in ros-industrial/abb abb_irb4600_support/urdf/irb4600_60_205_macro.xacro.
#   Axis ranges: 1 ±180°, 2 -90°..+150°, 3 -180°..+75°, 4 ±400°, 5 -125°..+120°, 6 ±400°.
#   Axis speeds: 175, 175, 175, 250, 250, 360 °/s.
#   Acceleration limits of joints 1-3 (36.7544, 27.4534, 32.3333 rad/s²) and the torque limit (400 N·m) are
#   the paper's. Joints 4-6 are ours: the paper's joint 1-3 values scaled by the datasheet speed ratio of the
#   wrist to the main axes (250/175 ≈ 1.43, 360/175 ≈ 2.06) and rounded down: 45, 45, 60 rad/s².
#   Torque 400 N·m on ALL joints (the paper gives one number; on the wrists it is generous, so the wrists
#   are in practice limited by their velocity/acceleration limits).
#   INERTIAS ARE ESTIMATES (links as solid boxes/cylinders, 96.5 kg in all, see paper-arm.urdf), light enough
#   that the static gravity load on the paper's paths stays well below 400 N·m. A real IRB 4600 is much heavier
#   with much stronger gearboxes: do not use this profile's dynamics for a real IRB 4600.
#
# home and tool_orientation are chosen so the paper's paths solve on one IK branch (elbow up, joint 5 < 0),
# away from singularities and joint limits, with this fixed tool orientation:
#   line  (1.4507, 0.2558, 0.4899) m -> (-0.3334, -0.9160, -0.1551) m (2.23 m long, joint 1 turns ~120°);
#   circle centre (0.80, 0.10, 0.36) m, radius 0.08 m, horizontal (normal +z).
#   Tool z axis (the flange normal) along (-0.6, 0.8, -0.3)/|.| in the base frame, i.e. pointing left-back
#   and 17° down, tool x horizontal. A tool pointing straight down does NOT work for the line: with joint 1
#   sweeping 120° the forearm becomes parallel to the tool axis (wrist singularity, joint 5 -> 0) near
#   s = 0.92 m. With this orientation, over both paths: |joint 5| >= 0.94 rad, smallest Jacobian singular
#   value ~0.40 (threshold 0.02), smallest margin to a joint limit 0.24 rad (joint 3, upper limit).
#   The line ends 0.155 m below the base frame origin (the mounting face): the arm is assumed on a riser.
#
# Friction: not modelled (coulomb_friction / viscous_friction omitted = 0): no published values.
#
# Drives: 17-bit (131072 counts/rev) motor encoders; main axes 121:1, wrist 81:1 and 51:1 gears; the largest
#   range, ±400° on joint 4, is ±11.8e6 counts, well inside int32.
name: paper-arm
description: six-axis industrial arm, ABB IRB 4600-60/2.05 kinematics, paper's limits, estimated inertias
urdf: paper-arm.urdf
tool_frame: tool0
servo_period: 0.004
home: [0.0, 0.6, 0.2, -2.2, -1.6, 2.2]
# tool z along (-0.6, 0.8, -0.3)/|.|, tool x = base z × tool z (horizontal); see above
tool_orientation: [0.2537073004040626, -0.7611219012121878, -0.5662980235663414, 0.18876600785544712]
bus: {interface: virtual, channel: vsgate, bitrate: 1000000}
streaming:
  start_tolerance: 0.01          # rad
  following_error_window: 0.1    # rad at the joint
  heartbeat_period: 0.1          # s
  heartbeat_timeout: 0.5         # s
  max_bus_load: 0.7              # fraction
joints:
  - name: joint_1
    position: [-3.141592653589793, 3.141592653589793]      # ±180°
    velocity: 3.0543261909900767                            # 175°/s
    acceleration: 36.7544
    torque: 400.0
    drive: {node_id: 1, counts_per_rev: 131072, gear_ratio: 121.0, direction: 1, zero_offset: 0}
  - name: joint_2
    position: [-1.5707963267948966, 2.6179938779914944]     # -90°..+150°
    velocity: 3.0543261909900767                            # 175°/s
    acceleration: 27.4534
    torque: 400.0
    drive: {node_id: 2, counts_per_rev: 131072, gear_ratio: 121.0, direction: -1, zero_offset: 2048}
  - name: joint_3
    position: [-3.141592653589793, 1.3089969389957472]      # -180°..+75°
    velocity: 3.0543261909900767                            # 175°/s
    acceleration: 32.3333
    torque: 400.0
    drive: {node_id: 3, counts_per_rev: 131072, gear_ratio: 121.0, direction: 1, zero_offset: -4096}
  - name: joint_4
    position: [-6.981317007977318, 6.981317007977318]      # ±400°
    velocity: 4.363323129985824                             # 250°/s
    acceleration: 45.0
    torque: 400.0
    drive: {node_id: 4, counts_per_rev: 131072, gear_ratio: 81.0, direction: 1, zero_offset: 0}
  - name: joint_5
    position: [-2.181661564992912, 2.0943951023931953]      # -125°..+120°
    velocity: 4.363323129985824                             # 250°/s
    acceleration: 45.0
    torque: 400.0
    drive: {node_id: 5, counts_per_rev: 131072, gear_ratio: 81.0, direction: -1, zero_offset: 0}
  - name: joint_6
    position: [-6.981317007977318, 6.981317007977318]      # ±400°
    velocity: 6.283185307179586                             # 360°/s
    acceleration: 60.0
    torque: 400.0
    drive: {node_id: 6, counts_per_rev: 131072, gear_ratio: 51.0, direction: 1, zero_offset: 0}
