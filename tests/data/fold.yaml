# A UR10 alone whose program folds its welding torch into its own upper arm (self-collision at
# about 72 % of the way, t ~ 2.9 s); the post stands far off.
cell: fold
rate_hz: 100
robots:
  - id: ur10
    urdf: package://example-robot-data/robots/ur_description/urdf/ur10_robot.urdf
    tool:
      mesh: ../../cells/meshes/welding_torch.stl
      link: wrist_3_link
      pose: {xyz: [0.0, 0.0922, 0.0], rpy: [-1.5707963267948966, 0.0, 0.0]}
    braking: {decel: 2.5, jerk: 25.0}
    self_collision:  # as in cells/two_arm.yaml: pairs that cannot meet
      allowed: [[base_link, upper_arm_link], [wrist_1_link, wrist_3_link], [wrist_1_link, ee_link], [wrist_2_link, ee_link], [wrist_1_link, tool], [wrist_2_link, tool]]
    program:
      waypoints:
        - {q: [0.0, -1.57, 1.0, -1.57, -1.57, 0.0]}
        - {q: [0.0, -1.57, 2.9, 0.0, -1.57, 0.0], t: 4.0}
obstacles:
  - {id: post, shape: box, size: [0.1, 0.1, 0.5], pose: {xyz: [-1.5, -1.5, 0.25]}}
policy:
  kind: constant
  law: linear
