"""Sylvan sim: the pybullet world, quadrotor, sensors, simulator loop, camera server and autopilot."""
