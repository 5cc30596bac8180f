"""The onboard navigator: mission config, survey planning, state machine, local planners, follower, runner.

Imports no ``sim`` (held by import-linter): it runs on a real drone.
"""
