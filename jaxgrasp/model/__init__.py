"""The physics and the problem: kinematics, hands, contacts, grasp matrix, objectives, quality, problem."""
