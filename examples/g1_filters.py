"""The Unitree G1 protected by both safety filters, from its URDF in the example-robot-data wheel.

    pip install example-robot-data
    python examples/g1_filters.py

Every collision mesh and cylinder of the URDF becomes an enclosing capsule or box; the base
filter slows a 1 m/s command toward a wall, and the end-effector filter tracks a left-hand
target through a board only up to the clearance, and a right-hand target inside the torso only
up to the self-collision clearance.
"""

import coal
import numpy as np
import pinocchio as pin

from recal.safety import (BaseFilterConfig, BaseVelocityFilter, EndEffectorFilter, EndEffectorFilterConfig,
                          PrimitiveObstacles)
from recal.safety.robots import G1_ARM_JOINTS, G1_HANDS, g1_arms_forward, g1_geometry
from recal.safety.self_collision import SelfCollisionPairs

geometry = g1_geometry()  # fixed base at the pelvis: x forward, y left, z up
model = geometry.model
q = g1_arms_forward(model)
for fit in geometry.fit_report[:6]:
    print(f"{fit.name:28s} {fit.source:8s} -> {fit.kind:7s} volume overhead {fit.overhead:5.0%}")

# --- a base command of 1 m/s toward a wall 0.5 m ahead
base = BaseVelocityFilter(g1_geometry(), BaseFilterConfig(dt=0.02))
wall = PrimitiveObstacles([coal.Box(0.1, 3.0, 3.0)], [np.array([0.5, 0.0, 0.0])])
result = base.filter(q, np.array([1.0, 0.0, 0.0]), wall)
print("base command (1, 0, 0) ->", result.command.round(3), "min h", round(result.min_barrier, 3))

# --- hand targets: the left one through a board, the right one inside the torso
arms = EndEffectorFilter(geometry, list(G1_ARM_JOINTS), list(G1_HANDS),
                         config=EndEffectorFilterConfig(dt=0.02, joint_velocity_scale=0.1), use_height=False,
                         posture=q[[model.joints[model.getJointId(n)].idx_q for n in G1_ARM_JOINTS]],
                         self_collision=SelfCollisionPairs(q, d_min=0.02))
data = model.createData()
pin.framesForwardKinematics(model, data, q)
targets = np.array([data.oMf[model.getFrameId(h)].translation for h in G1_HANDS])
board = PrimitiveObstacles([coal.Box(0.02, 0.4, 0.4)], [targets[0] + (0.12, 0.0, 0.0)])
targets[0] += (0.3, 0.0, 0.0)
targets[1] = (0.0, 0.0, 0.25)
for _ in range(100):
    step = arms.filter(q, None, targets, board)
    q[arms.arm_q] = step.arm_joint_targets
print("hands reached", step.hand_positions.round(3).tolist(), "for targets", targets.round(3).tolist())
print("min h (board and self pairs)", round(step.min_barrier, 4))
