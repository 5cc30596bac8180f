"""Sylvan detection: the runtime the drone runs, and the training that builds it from the simulator."""
