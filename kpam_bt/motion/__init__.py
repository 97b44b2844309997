"""The Pinocchio model of the Panda, inverse kinematics, trajectories and grasp planning."""
