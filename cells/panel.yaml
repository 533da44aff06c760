# Scenario 1 of the paper: a redundant 7-dof arm (xArm7) with a welding torch working along a
# 1.47 x 1.87 m panel whose face is 0.45 m from the arm's base. A clamp on the panel swings in
# over the seam while the torch runs along it (its motion is played by the simulator).
cell: panel
rate_hz: 250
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
    program:
      loop: false
      waypoints:
        - {q: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]}
        - {q: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], t: 1.0}
obstacles:
  - id: panel
    shape: box
    size: [0.02, 1.47, 1.87]
    pose: {xyz: [0.46, 0.0, 0.935]}
    dynamic: false
policy:
  kind: constant
  d_min: 0.02
  d_max: 0.45
  d_bar: 0.3
