"""The base layer: frames, messages and contracts, errors, config, calibration, datasets, estimation, mapping.

Imports nothing of the project (held by import-linter).
"""
