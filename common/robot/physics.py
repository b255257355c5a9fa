"""The physics step the robot model is simulated at, shared by the simulator, the controller and the runner."""

PHYSICS_DT = 0.002  # [s] iiwa14_wsg50.xml's <option timestep> (tests/test_robot_model.py checks they agree)
