# Two Universal Robots UR5e arms with LEAP hands: the commonest low-cost dexterous setup.
# The UR5e's URDF is the user's (Universal Robots' terms allow simulation use but not every
# redistribution): set BUNNY_UR5E_DIR to the folder holding ur5e.urdf and its meshes (dex-urdf's
# robots/arm/ur5e, or UR's own description converted to URDF). The LEAP hands ship with the
# package (MIT): leap_hand/.
format: 1
name: ur5e-leap
description: Universal Robots UR5e + LEAP hand, bimanual
arm:
  urdf: ${BUNNY_UR5E_DIR}/ur5e.urdf
  hardware: ur-rtde
  base_link: base_link
  flange_link: ee_link
  joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]
  # Palm down, fingers forward, 35 cm over the table, the wrist above the flange (wrist_2 at +90°):
  # in UR's usual home (tool down, wrist_2 at -90°) a hand turned fingers-forward near the table
  # has the wrist under it, and the arm cannot lower the hand to grasp.
  home_rad: [-0.1, -1.64, 1.99, -0.36, 1.47, 0.0]
  sim:  # estimates: a stiff position servo, as the xArm7's
    kp_nm_per_rad: [2000.0, 2000.0, 1500.0, 800.0, 800.0, 400.0]
    damping_nms_per_rad: [80.0, 80.0, 60.0, 30.0, 30.0, 15.0]
hands:
  right:
    urdf: leap_hand/leap_hand_right.urdf
    hardware: leap-dynamixel
    base_link: base
    joints: ["0", "1", "2", "3", "4", "5", "6", "7", "8", "9", "10", "11", "12", "13", "14", "15"]
    fingertips: [thumb_tip_head, index_tip_head, middle_tip_head, ring_tip_head]
    # No touch sensors: in simulation the fingertips sense contact.
    # The base frame is the operator's: x out of the palm, z towards the fingers, y towards the thumb
    # (the left hand mirrored, as the left operator frame is).
    operator_frame_rpy_rad: [0.0, 0.0, 0.0]
    vectors:  # wrist -> fingertips (MANO-21 tips 4 8 12 16; the LEAP hand has no little finger)
      - {human_origin: 0, human_task: 4, robot_origin: base, robot_task: thumb_tip_head}
      - {human_origin: 0, human_task: 8, robot_origin: base, robot_task: index_tip_head}
      - {human_origin: 0, human_task: 12, robot_origin: base, robot_task: middle_tip_head}
      - {human_origin: 0, human_task: 16, robot_origin: base, robot_task: ring_tip_head}
    scale: 1.3  # minimises the mean vector error over the scripted poses (bench_hand_retarget.py)
    sim: {kp_nm_per_rad: 3.0, damping_nms_per_rad: 0.1}
    # bunny eval's side grasp (the task suite grasps with the right hand). The LEAP palm's face is
    # 3.4 cm out of its base frame and its fingers flex from 13 cm along it; its thumb swung out of
    # the palm would stand 13 cm off it, so it comes in the palm's plane. The toy over the palm, the
    # hand 2 cm higher than the Ability's: the fingers wrap its neck and the thumb closes over its
    # head. Tried (bunny eval --tasks pick-place, seeds 0-4 or 0-2): toy 11.5 cm along at 8 cm 1/3,
    # 10 cm along 1/5, 7 cm along 5/8; the thumb kept still 0/5; 7 cm along at 10 cm 5/5.
    grasp: {depth_m: 0.07, palm_gap_m: 0.039, height_m: 0.10, approach_m: 0.06,
            approach_thumb_deg: [0.0, 0.0, 0.0, 0.0]}
  left:
    urdf: leap_hand/leap_hand_left.urdf
    hardware: leap-dynamixel
    base_link: base
    joints: ["0", "1", "2", "3", "4", "5", "6", "7", "8", "9", "10", "11", "12", "13", "14", "15"]
    fingertips: [thumb_tip_head, index_tip_head, middle_tip_head, ring_tip_head]
    # No touch sensors: in simulation the fingertips sense contact.
    # The base frame is the operator's: x out of the palm, z towards the fingers, y towards the thumb
    # (the left hand mirrored, as the left operator frame is).
    operator_frame_rpy_rad: [0.0, 0.0, 0.0]
    vectors:  # wrist -> fingertips (MANO-21 tips 4 8 12 16; the LEAP hand has no little finger)
      - {human_origin: 0, human_task: 4, robot_origin: base, robot_task: thumb_tip_head}
      - {human_origin: 0, human_task: 8, robot_origin: base, robot_task: index_tip_head}
      - {human_origin: 0, human_task: 12, robot_origin: base, robot_task: middle_tip_head}
      - {human_origin: 0, human_task: 16, robot_origin: base, robot_task: ring_tip_head}
    scale: 1.3  # minimises the mean vector error over the scripted poses (bench_hand_retarget.py)
    sim: {kp_nm_per_rad: 3.0, damping_nms_per_rad: 0.1}
mount:  # the hand's z (towards the fingers) along ee_link's x (out of the tool flange)
  right: {rpy_rad: [0.0, 1.5707963267948966, 0.0]}
  left: {rpy_rad: [0.0, 1.5707963267948966, 0.0]}
placement:
  right: {xyz_m: [0.0, -0.4, 0.0]}
  left: {xyz_m: [0.0, 0.4, 0.0]}
