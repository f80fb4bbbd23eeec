"""The simulated world: the robot models, the scene of N worlds (Newton and MuJoCo Warp), the arm's
kinematics, the throws and the throw-back's reference."""
