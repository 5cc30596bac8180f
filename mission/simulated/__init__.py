"""Composition of simulated runs: ``sylvan fly`` in process or served, the station embedded in a flight,
``SimVehicle``, the reports against the simulator's truth."""
