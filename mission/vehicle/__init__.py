"""The MAVLink vehicle client (pymavlink), by capability as MAVSDK: connection, telemetry, action, offboard,
mission, RC, external navigation; the MAVLink ``VehicleLink`` and the camera-stream client.

Imports only ``mapping`` (held by import-linter).
"""
