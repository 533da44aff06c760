# Scenario 2 of the paper: two 6-dof arms (UR5 ~ SMART5 SIX, UR10 ~ SMART5 NS12) working
# close to each other and to a static block whose nearest face is 0.41 m from the UR5 base
# axis and 0.64 m from the UR10 base axis (bases 1 m apart, the block off to +y).
cell: two_arm
rate_hz: 100
max_pose_age_s: 0.1
robots:
  - id: ur5
    urdf: package://example-robot-data/robots/ur_description/urdf/ur5_robot.urdf
    base: {xyz: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 0.0]}
    geometry: collision
    tool:
      mesh: meshes/gripper.stl
      link: wrist_3_link
      pose: {xyz: [0.0, 0.0823, 0.0], rpy: [-1.5707963267948966, 0.0, 0.0]}
    braking: {decel: 3.0, jerk: 30.0}
    # Own-link pairs that cannot meet (never within 1 cm in 1,500 random configurations, the way
    # MoveIt's setup assistant finds "never in collision"): left out of self-collision.
    self_collision:
      allowed: [[wrist_1_link, wrist_3_link], [wrist_1_link, ee_link], [wrist_2_link, ee_link], [wrist_1_link, tool], [wrist_2_link, tool]]
    program:
      loop: false
      waypoints:
        - {q: [-2.6, -1.6, 1.4, -1.37, -1.57, 0.0]}
        - {q: [-2.6, -1.6, 1.4, -1.37, -1.57, 0.0], t: 3.0}
        - {q: [-0.846, -1.22, 1.318, -1.669, -1.57, 0.0], t: 4.0}
        - {q: [-0.846, -1.22, 1.318, -1.669, -1.57, 0.0], t: 4.4}
        - {q: [-2.6, -1.6, 1.4, -1.37, -1.57, 0.0], t: 6.6}
  - id: ur10
    urdf: package://example-robot-data/robots/ur_description/urdf/ur10_robot.urdf
    base: {xyz: [1.0, 0.0, 0.0], rpy: [0.0, 0.0, 3.141592653589793]}
    geometry: collision
    tool:
      mesh: meshes/welding_torch.stl
      link: wrist_3_link
      pose: {xyz: [0.0, 0.0922, 0.0], rpy: [-1.5707963267948966, 0.0, 0.0]}
    braking: {decel: 2.5, jerk: 25.0}
    # Own-link pairs that cannot meet (never within 1 cm in 1,500 random configurations, the way
    # MoveIt's setup assistant finds "never in collision"): left out of self-collision.
    self_collision:
      allowed: [[base_link, upper_arm_link], [wrist_1_link, wrist_3_link], [wrist_1_link, ee_link], [wrist_2_link, ee_link], [wrist_1_link, tool], [wrist_2_link, tool]]
    program:
      loop: false
      waypoints:
        - {q: [2.2, -1.6, 1.4, -1.37, -1.57, 0.0]}
        - {q: [0.416, -1.555, 2.085, -2.101, -1.57, 0.0], t: 2.0}
        - {q: [0.416, -1.555, 2.085, -2.101, -1.57, 0.0], t: 4.0}
        - {q: [2.2, -1.6, 1.4, -1.37, -1.57, 0.0], t: 6.0}
obstacles:
  - id: block
    shape: box
    size: [0.39, 0.25, 1.5]
    pose: {xyz: [0.30205, 0.52078, 0.75]}
    dynamic: false
policy:
  kind: constant
  # eq. (1) literally (law rate_independent or paper) shrinks the override geometrically while a
  # link approaches inside d_max, so a robot that has to pass closer than d_max creeps at the
  # approach deadband; the linear law scales the speed with the gap instead.
  law: linear
  d_min: 0.02
  d_max: 0.45
  d_bar: 0.3
