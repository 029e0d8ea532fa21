"""robot-driver: the only service that moves a robot (MuJoCo simulation or xArm7 + Ability hands)."""
