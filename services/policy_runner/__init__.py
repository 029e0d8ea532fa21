"""policy-runner: a learned policy drives the robot through arm-control's and hand-retarget's checks."""
