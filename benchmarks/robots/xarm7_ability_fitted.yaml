# The project's robot with collision spheres fitted to its generated URDFs instead of its
# hand-placed ones (issue 20, item 3): the task suite's measurement of the fitted spheres,
#   bunny eval --robot benchmarks/robots/xarm7_ability_fitted.yaml --tasks pick-place lift-box handover pour --systems ours
# Everything else is xarm7-ability's: the xArm7 teleoperation speed caps and the hands' 6 rad/s,
# which the project's robot gets by name, are written as limits here.
format: 1
name: xarm7-ability-fitted
description: UFactory xArm7 + PSYONIC Ability hand (large), bimanual, fitted collision spheres
arm:
  urdf: builtin:arm
  hardware: xarm
  base_link: link_base
  flange_link: link7
  joints: [joint1, joint2, joint3, joint4, joint5, joint6, joint7]
  home_rad: [0.0, -0.6, 0.0, 0.9, 0.0, 1.5, 0.0]
  sim:
    kp_nm_per_rad: [2000.0, 2000.0, 1500.0, 1500.0, 800.0, 800.0, 400.0]
    damping_nms_per_rad: [80.0, 80.0, 60.0, 60.0, 30.0, 30.0, 15.0]
  limits: {joint1: {velocity_rad_s: 0.8}, joint2: {velocity_rad_s: 0.8}, joint3: {velocity_rad_s: 0.8},
           joint4: {velocity_rad_s: 0.8}, joint5: {velocity_rad_s: 1.0}, joint6: {velocity_rad_s: 1.0},
           joint7: {velocity_rad_s: 1.5}}
hands:
  right:
    urdf: builtin:hand
    hardware: ability
    base_link: base
    # The real hand's wire order: index, middle, ring, pinky, thumb flexor, thumb rotator.
    joints: [index_q1, middle_q1, ring_q1, pinky_q1, thumb_q2, thumb_q1]
    # The PIPs follow the MCPs by the exact four-bar (the URDF's mimic tags carry its linear fit).
    mimic:
      - {joint: index_q2, source: index_q1, multiplier: 1.05851325, law: ability_pip}
      - {joint: middle_q2, source: middle_q1, multiplier: 1.05851325, law: ability_pip}
      - {joint: ring_q2, source: ring_q1, multiplier: 1.05851325, law: ability_pip}
      - {joint: pinky_q2, source: pinky_q1, multiplier: 1.05851325, law: ability_pip}
    fingertips: [thumb_tip, index_tip, middle_tip, ring_tip, pinky_tip]
    # Six FSRs per finger (PSYONIC's published positions; links of the same name in the model).
    touch_sensors:
      - {name: index_fsr0}
      - {name: index_fsr1}
      - {name: index_fsr2}
      - {name: index_fsr3}
      - {name: index_fsr4}
      - {name: index_fsr5}
      - {name: middle_fsr0}
      - {name: middle_fsr1}
      - {name: middle_fsr2}
      - {name: middle_fsr3}
      - {name: middle_fsr4}
      - {name: middle_fsr5}
      - {name: ring_fsr0}
      - {name: ring_fsr1}
      - {name: ring_fsr2}
      - {name: ring_fsr3}
      - {name: ring_fsr4}
      - {name: ring_fsr5}
      - {name: pinky_fsr0}
      - {name: pinky_fsr1}
      - {name: pinky_fsr2}
      - {name: pinky_fsr3}
      - {name: pinky_fsr4}
      - {name: pinky_fsr5}
      - {name: thumb_fsr0}
      - {name: thumb_fsr1}
      - {name: thumb_fsr2}
      - {name: thumb_fsr3}
      - {name: thumb_fsr4}
      - {name: thumb_fsr5}
    # x out of the palm = base +y, z = base +z (towards the fingers), y towards the thumb = base -x.
    operator_frame_rpy_rad: [0.0, 0.0, 1.5707963267948966]
    vectors:  # wrist -> fingertips; MANO-21 tips 4 8 12 16 20
      - {human_origin: 0, human_task: 4, robot_origin: base, robot_task: thumb_tip}
      - {human_origin: 0, human_task: 8, robot_origin: base, robot_task: index_tip}
      - {human_origin: 0, human_task: 12, robot_origin: base, robot_task: middle_tip}
      - {human_origin: 0, human_task: 16, robot_origin: base, robot_task: ring_tip}
      - {human_origin: 0, human_task: 20, robot_origin: base, robot_task: pinky_tip}
    scale: 0.9
    sim: {kp_nm_per_rad: 4.0, damping_nms_per_rad: 0.05}
    limits: {index_q1: {velocity_rad_s: 6.0}, middle_q1: {velocity_rad_s: 6.0}, ring_q1: {velocity_rad_s: 6.0},
             pinky_q1: {velocity_rad_s: 6.0}, thumb_q2: {velocity_rad_s: 6.0}, thumb_q1: {velocity_rad_s: 6.0}}
  left:
    urdf: builtin:hand
    hardware: ability
    base_link: base
    # The real hand's wire order: index, middle, ring, pinky, thumb flexor, thumb rotator.
    joints: [index_q1, middle_q1, ring_q1, pinky_q1, thumb_q2, thumb_q1]
    # The PIPs follow the MCPs by the exact four-bar (the URDF's mimic tags carry its linear fit).
    mimic:
      - {joint: index_q2, source: index_q1, multiplier: 1.05851325, law: ability_pip}
      - {joint: middle_q2, source: middle_q1, multiplier: 1.05851325, law: ability_pip}
      - {joint: ring_q2, source: ring_q1, multiplier: 1.05851325, law: ability_pip}
      - {joint: pinky_q2, source: pinky_q1, multiplier: 1.05851325, law: ability_pip}
    fingertips: [thumb_tip, index_tip, middle_tip, ring_tip, pinky_tip]
    # Six FSRs per finger (PSYONIC's published positions; links of the same name in the model).
    touch_sensors:
      - {name: index_fsr0}
      - {name: index_fsr1}
      - {name: index_fsr2}
      - {name: index_fsr3}
      - {name: index_fsr4}
      - {name: index_fsr5}
      - {name: middle_fsr0}
      - {name: middle_fsr1}
      - {name: middle_fsr2}
      - {name: middle_fsr3}
      - {name: middle_fsr4}
      - {name: middle_fsr5}
      - {name: ring_fsr0}
      - {name: ring_fsr1}
      - {name: ring_fsr2}
      - {name: ring_fsr3}
      - {name: ring_fsr4}
      - {name: ring_fsr5}
      - {name: pinky_fsr0}
      - {name: pinky_fsr1}
      - {name: pinky_fsr2}
      - {name: pinky_fsr3}
      - {name: pinky_fsr4}
      - {name: pinky_fsr5}
      - {name: thumb_fsr0}
      - {name: thumb_fsr1}
      - {name: thumb_fsr2}
      - {name: thumb_fsr3}
      - {name: thumb_fsr4}
      - {name: thumb_fsr5}
    # x out of the palm = base +y, z = base +z (towards the fingers), y towards the thumb = base -x.
    operator_frame_rpy_rad: [0.0, 0.0, 1.5707963267948966]
    vectors:  # wrist -> fingertips; MANO-21 tips 4 8 12 16 20
      - {human_origin: 0, human_task: 4, robot_origin: base, robot_task: thumb_tip}
      - {human_origin: 0, human_task: 8, robot_origin: base, robot_task: index_tip}
      - {human_origin: 0, human_task: 12, robot_origin: base, robot_task: middle_tip}
      - {human_origin: 0, human_task: 16, robot_origin: base, robot_task: ring_tip}
      - {human_origin: 0, human_task: 20, robot_origin: base, robot_task: pinky_tip}
    scale: 0.9
    sim: {kp_nm_per_rad: 4.0, damping_nms_per_rad: 0.05}
    limits: {index_q1: {velocity_rad_s: 6.0}, middle_q1: {velocity_rad_s: 6.0}, ring_q1: {velocity_rad_s: 6.0},
             pinky_q1: {velocity_rad_s: 6.0}, thumb_q2: {velocity_rad_s: 6.0}, thumb_q1: {velocity_rad_s: 6.0}}
mount:  # the hand's base on link7's origin, no rotation (PSYONIC's own xArm7 model)
  right: {}
  left: {}
placement:  # both arms face +x, 0.8 m apart, on the table top's height
  right: {xyz_m: [0.0, -0.4, 0.0]}
  left: {xyz_m: [0.0, 0.4, 0.0]}
spheres: {fitted: true}
