"""The simulated ArduCopter-like MAVLink vehicle: flight logic, MAVLink server, missions, parameters,
telemetry, and its ``sylvan sim`` commands."""
