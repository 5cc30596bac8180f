"""What the drone runs to see life: detector and crop networks, checkpoints, catalogue, novelty, Spotter.

Imports only ``mapping`` (held by import-linter).
"""
