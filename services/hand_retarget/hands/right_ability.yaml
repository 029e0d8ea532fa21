# PSYONIC Ability Hand (large), right: the bunny.robots model, 6 active joints, 4 four-bar PIPs.
name: ability_right
side: right
model: {builtin: hand}
# Command order = the real hand's wire order: index, middle, ring, pinky, thumb flexor, rotator.
active_joints: [index_q1, middle_q1, ring_q1, pinky_q1, thumb_q2, thumb_q1]
full_joints: [thumb_q1, thumb_q2, index_q1, index_q2, middle_q1, middle_q2, ring_q1, ring_q2, pinky_q1, pinky_q2]
# PIP = c(MCP): linear law q2 = 1.05851325 q1 (the URDF mimic), or the exact four-bar.
coupling: exact
passive_joints:
  - {joint: index_q2, source: index_q1, multiplier: 1.05851325, exact_law: ability_pip}
  - {joint: middle_q2, source: middle_q1, multiplier: 1.05851325, exact_law: ability_pip}
  - {joint: ring_q2, source: ring_q1, multiplier: 1.05851325, exact_law: ability_pip}
  - {joint: pinky_q2, source: pinky_q1, multiplier: 1.05851325, exact_law: ability_pip}
# Wrist -> fingertip vectors; human indices in the MANO-21 layout (tips 4 8 12 16 20).
vectors:
  - {human_origin: 0, human_task: 4, robot_origin: base, robot_task: thumb_tip}
  - {human_origin: 0, human_task: 8, robot_origin: base, robot_task: index_tip}
  - {human_origin: 0, human_task: 12, robot_origin: base, robot_task: middle_tip}
  - {human_origin: 0, human_task: 16, robot_origin: base, robot_task: ring_tip}
  - {human_origin: 0, human_task: 20, robot_origin: base, robot_task: pinky_tip}
scale: 0.9  # minimises the mean vector error over open, fist, pinch, spread, relaxed, point (bunny.human_hand)
smoothness_weight: 1.0e-4
# Operator hand frame (x out of the palm, z wrist -> middle tip, y pinky -> thumb) in the robot
# base frame (z towards the fingers, +y palm side, thumb at -x): x_op = +y, y_op = -x,
# z_op = +z. The same for both sides, since the left operator frame and the left hand are both
# mirrored.
R_robot_operator:
  - [0.0, -1.0, 0.0]
  - [1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0]
filter: {alpha: 0.5, max_speed_rad_s: 6.0, max_dt_s: 0.05}
