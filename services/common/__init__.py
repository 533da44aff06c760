"""Code every service shares: the cell model, robot geometry and kinematics, the distance engine."""
