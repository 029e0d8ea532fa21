"""Robot models authored from published kinematics: xArm7, Ability hands, the bimanual scene."""
