# Collision spheres per link: center_m in that link's frame (metres), radius_m (metres).
# Generated once from the capsules/boxes of description.py (spheres along each capsule axis,
# spaced at most one radius apart; a 3x3 grid inside the palm box), then kept as data.
# tests/test_robot_models.py checks they stay inside the geoms of their link.
format_version: 1
xarm7:
  link_base:
    - {center_m: [0.0, 0.0, 0.06], radius_m: 0.06}
    - {center_m: [0.0, 0.0, 0.1], radius_m: 0.06}
  link1:
    - {center_m: [0.0, 0.0, -0.1], radius_m: 0.06}
    - {center_m: [0.0, 0.0, -0.05], radius_m: 0.06}
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.06}
  link2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.055}
    - {center_m: [0.0, -0.04, 0.0], radius_m: 0.055}
    - {center_m: [0.0, -0.08, 0.0], radius_m: 0.055}
    - {center_m: [0.0, -0.12, 0.0], radius_m: 0.055}
  link3:
    - {center_m: [0.0, 0.0, -0.14], radius_m: 0.05}
    - {center_m: [0.0, 0.0, -0.093333], radius_m: 0.05}
    - {center_m: [0.0, 0.0, -0.046667], radius_m: 0.05}
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.05}
  link4:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.05}
    - {center_m: [0.03875, 0.0, 0.0], radius_m: 0.05}
    - {center_m: [0.0775, 0.0, 0.0], radius_m: 0.05}
    - {center_m: [0.0775, -0.04, 0.0], radius_m: 0.04}
    - {center_m: [0.0775, -0.08, 0.0], radius_m: 0.04}
    - {center_m: [0.0775, -0.12, 0.0], radius_m: 0.04}
    - {center_m: [0.0775, -0.16, 0.0], radius_m: 0.04}
  link5:
    - {center_m: [0.0, 0.0, -0.16], radius_m: 0.04}
    - {center_m: [0.0, 0.0, -0.126667], radius_m: 0.04}
    - {center_m: [0.0, 0.0, -0.093333], radius_m: 0.04}
    - {center_m: [0.0, 0.0, -0.06], radius_m: 0.04}
  link6:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.045}
    - {center_m: [0.038, 0.0, 0.0], radius_m: 0.045}
    - {center_m: [0.076, 0.0, 0.0], radius_m: 0.045}
    - {center_m: [0.076, 0.025, 0.0], radius_m: 0.045}
    - {center_m: [0.076, 0.05, 0.0], radius_m: 0.045}
  link7:
    - {center_m: [0.0, 0.0, -0.035], radius_m: 0.04}
    - {center_m: [0.0, 0.0, -0.015], radius_m: 0.04}
ability_hand_right:
  base:
    - {center_m: [-0.026, -0.004, 0.018], radius_m: 0.016}
    - {center_m: [0.0, -0.004, 0.018], radius_m: 0.016}
    - {center_m: [0.026, -0.004, 0.018], radius_m: 0.016}
    - {center_m: [-0.026, -0.004, 0.048], radius_m: 0.016}
    - {center_m: [0.0, -0.004, 0.048], radius_m: 0.016}
    - {center_m: [0.026, -0.004, 0.048], radius_m: 0.016}
    - {center_m: [-0.026, -0.004, 0.078], radius_m: 0.016}
    - {center_m: [0.0, -0.004, 0.078], radius_m: 0.016}
    - {center_m: [0.026, -0.004, 0.078], radius_m: 0.016}
  thumb_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.0115}
    - {center_m: [0.009276, 0.0, 0.004917], radius_m: 0.0115}
    - {center_m: [0.018552, 0.0, 0.009834], radius_m: 0.0115}
    - {center_m: [0.027828, 0.0, 0.014751], radius_m: 0.0115}
  thumb_L2:
    - {center_m: [0.0104, 0.005602, 0.001397], radius_m: 0.0115}
    - {center_m: [0.01872, 0.010083, 0.002515], radius_m: 0.0115}
    - {center_m: [0.027041, 0.014565, 0.003632], radius_m: 0.0115}
    - {center_m: [0.035361, 0.019046, 0.00475], radius_m: 0.0115}
    - {center_m: [0.043681, 0.023527, 0.005867], radius_m: 0.0115}
    - {center_m: [0.052001, 0.028009, 0.006985], radius_m: 0.0115}
  index_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  index_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
  middle_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  middle_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
  ring_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  ring_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
  pinky_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  pinky_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
ability_hand_left:
  base:
    - {center_m: [-0.026, -0.004, 0.018], radius_m: 0.016}
    - {center_m: [0.0, -0.004, 0.018], radius_m: 0.016}
    - {center_m: [0.026, -0.004, 0.018], radius_m: 0.016}
    - {center_m: [-0.026, -0.004, 0.048], radius_m: 0.016}
    - {center_m: [0.0, -0.004, 0.048], radius_m: 0.016}
    - {center_m: [0.026, -0.004, 0.048], radius_m: 0.016}
    - {center_m: [-0.026, -0.004, 0.078], radius_m: 0.016}
    - {center_m: [0.0, -0.004, 0.078], radius_m: 0.016}
    - {center_m: [0.026, -0.004, 0.078], radius_m: 0.016}
  thumb_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.0115}
    - {center_m: [0.009276, 0.0, -0.004917], radius_m: 0.0115}
    - {center_m: [0.018552, 0.0, -0.009834], radius_m: 0.0115}
    - {center_m: [0.027828, 0.0, -0.014751], radius_m: 0.0115}
  thumb_L2:
    - {center_m: [0.0104, 0.005602, -0.001397], radius_m: 0.0115}
    - {center_m: [0.01872, 0.010083, -0.002515], radius_m: 0.0115}
    - {center_m: [0.027041, 0.014565, -0.003632], radius_m: 0.0115}
    - {center_m: [0.035361, 0.019046, -0.00475], radius_m: 0.0115}
    - {center_m: [0.043681, 0.023527, -0.005867], radius_m: 0.0115}
    - {center_m: [0.052001, 0.028009, -0.006985], radius_m: 0.0115}
  index_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  index_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
  middle_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  middle_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
  ring_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  ring_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
  pinky_L1:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007695, 0.000652, 0.0], radius_m: 0.009}
    - {center_m: [0.015389, 0.001303, 0.0], radius_m: 0.009}
    - {center_m: [0.023084, 0.001955, 0.0], radius_m: 0.009}
    - {center_m: [0.030778, 0.002606, 0.0], radius_m: 0.009}
    - {center_m: [0.038473, 0.003258, 0.0], radius_m: 0.009}
  pinky_L2:
    - {center_m: [0.0, 0.0, 0.0], radius_m: 0.009}
    - {center_m: [0.007889, -0.0031, 0.0], radius_m: 0.009}
    - {center_m: [0.015777, -0.0062, 0.0], radius_m: 0.009}
    - {center_m: [0.023666, -0.0093, 0.0], radius_m: 0.009}
    - {center_m: [0.031554, -0.0124, 0.0], radius_m: 0.009}
