# Scenario 1 of the paper: a redundant 7-dof arm (xArm7) with a welding torch working along a
# 1.47 x 1.87 m panel whose face is 0.45 m from the arm's base. A clamp on the panel swings in
# over the seam while the torch runs along it (its motion is played by the simulator).
cell: panel
rate_hz: 100
max_pose_age_s: 0.1
robots:
  - id: xarm7
    urdf: package://example-robot-data/robots/xarm_description/urdf/xarm7.urdf
    base: {xyz: [0.0, 0.0, 0.0]}
    geometry: collision
    tool:
      mesh: meshes/welding_torch.stl
      link: link7
      pose: {xyz: [0.0, 0.0, 0.0]}
    braking: {decel: 3.0, jerk: 30.0}
    self_collision:  # pairs that cannot meet: link6 and the torch (on link7) stay 28.5 mm apart in every one of 1,500
      allowed: [[link6, tool]]  # random configurations within the limits, beyond self_d_max; measured every query otherwise
    program:
      loop: false
      waypoints:
        - {q: [-1.2, -0.6, 0.0, 1.6, 0.0, 2.2, 0.0]}
        - {q: [-0.273, -1.016, -0.877, 1.041, 0.311, 1.512, -0.621], t: 2.0}
        - {q: [-0.689, -1.603, -0.337, 0.602, 0.563, 1.629, -0.294], t: 3.5}
        - {q: [-0.771, -1.904, 0.264, 0.922, 0.887, 1.798, -0.046], t: 5.0}
        - {q: [-0.65, -1.586, 0.006, 1.391, 0.995, 1.947, 0.607], t: 6.0}
        - {q: [-1.2, -0.6, 0.0, 1.6, 0.0, 2.2, 0.0], t: 8.0}
obstacles:
  - id: panel
    shape: box
    size: [0.02, 1.47, 1.87]
    pose: {xyz: [0.46, 0.0, 0.935]}
    dynamic: false
  - id: clamp
    shape: box
    size: [0.06, 0.12, 0.10]
    dynamic: true
    motion:
      loop: false
      waypoints:
        - {xyz: [0.42, 0.0, 0.85], t: 0.0}
        - {xyz: [0.42, 0.0, 0.85], t: 2.0}
        - {xyz: [0.37, 0.0, 0.47], t: 3.0}
        - {xyz: [0.37, 0.0, 0.47], t: 4.5}
        - {xyz: [0.42, 0.0, 0.85], t: 5.5}
policy:
  kind: constant
  law: linear  # see cells/two_arm.yaml
  d_min: 0.02
  d_max: 0.45
  d_bar: 0.3
