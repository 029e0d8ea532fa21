# Two xArm7 arms (the project's model) with Inspire RH56 hands. The Inspire URDFs are the user's
# (dex-urdf's robots/hand/inspire_hand; its licence grants no redistribution): set
# BUNNY_INSPIRE_DIR to the folder holding inspire_hand_right.urdf, inspire_hand_left.urdf, meshes/.
format: 1
name: xarm7-inspire
description: UFactory xArm7 + Inspire RH56 hand, bimanual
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
hands:
  right:
    urdf: ${BUNNY_INSPIRE_DIR}/inspire_hand_right.urdf
    base_link: base
    # The RH56's actuator order: little, ring, middle, index, thumb bend, thumb rotation.
    joints: [pinky_proximal_joint, ring_proximal_joint, middle_proximal_joint, index_proximal_joint,
             thumb_proximal_pitch_joint, thumb_proximal_yaw_joint]
    mimic: urdf  # its 6 linkage joints, from the URDF's <mimic> tags
    fingertips: [thumb_tip, index_tip, middle_tip, ring_tip, pinky_tip]
    operator_frame_rpy_rad: [0.0, 0.0, 0.0]  # the base frame is the operator's (as the LEAP hand's)
    vectors:
      - {human_origin: 0, human_task: 4, robot_origin: base, robot_task: thumb_tip}
      - {human_origin: 0, human_task: 8, robot_origin: base, robot_task: index_tip}
      - {human_origin: 0, human_task: 12, robot_origin: base, robot_task: middle_tip}
      - {human_origin: 0, human_task: 16, robot_origin: base, robot_task: ring_tip}
      - {human_origin: 0, human_task: 20, robot_origin: base, robot_task: pinky_tip}
    scale: 1.2  # minimises the mean vector error over the scripted poses (bench_hand_retarget.py)
    sim: {kp_nm_per_rad: 3.0, damping_nms_per_rad: 0.05}
  left:
    urdf: ${BUNNY_INSPIRE_DIR}/inspire_hand_left.urdf
    base_link: base
    # The RH56's actuator order: little, ring, middle, index, thumb bend, thumb rotation.
    joints: [pinky_proximal_joint, ring_proximal_joint, middle_proximal_joint, index_proximal_joint,
             thumb_proximal_pitch_joint, thumb_proximal_yaw_joint]
    mimic: urdf  # its 6 linkage joints, from the URDF's <mimic> tags
    fingertips: [thumb_tip, index_tip, middle_tip, ring_tip, pinky_tip]
    operator_frame_rpy_rad: [0.0, 0.0, 0.0]  # the base frame is the operator's (as the LEAP hand's)
    vectors:
      - {human_origin: 0, human_task: 4, robot_origin: base, robot_task: thumb_tip}
      - {human_origin: 0, human_task: 8, robot_origin: base, robot_task: index_tip}
      - {human_origin: 0, human_task: 12, robot_origin: base, robot_task: middle_tip}
      - {human_origin: 0, human_task: 16, robot_origin: base, robot_task: ring_tip}
      - {human_origin: 0, human_task: 20, robot_origin: base, robot_task: pinky_tip}
    scale: 1.2  # minimises the mean vector error over the scripted poses (bench_hand_retarget.py)
    sim: {kp_nm_per_rad: 3.0, damping_nms_per_rad: 0.05}
mount:  # the palm (the hand's +x) facing link7's +y, as the Ability hand's does
  right: {rpy_rad: [0.0, 0.0, 1.5707963267948966]}
  left: {rpy_rad: [0.0, 0.0, 1.5707963267948966]}
placement:
  right: {xyz_m: [0.0, -0.4, 0.0]}
  left: {xyz_m: [0.0, 0.4, 0.0]}
