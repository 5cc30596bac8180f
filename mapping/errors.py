"""The one exception root of Sylvan and its areas.

Every error Sylvan raises on purpose derives from :class:`SylvanError` through the class of its area, so a
caller can catch all of Sylvan's errors, one area's, or one kind. Area classes also derive from the built-in
error a caller would naturally expect (``ValueError`` for bad input, ``RuntimeError`` for a failed
operation, ``TimeoutError`` for a missed deadline), so ``except ValueError`` keeps working at a boundary.

Errors carry what failed, as MAVSDK's ``ActionError(result, "arm()")`` does: ``origin`` names the call,
file or field (``"arm()"``, ``"mission.yaml:12"``), and is part of the message.
"""

from __future__ import annotations


class SylvanError(Exception):
    """Root of every error Sylvan raises on purpose.

    Args:
        message: what went wrong, for a person.
        origin: what failed (a call such as ``"arm()"``, a file, a field); appended to the message.
    """

    def __init__(self, message: str = "", *args: object, origin: str | None = None) -> None:
        super().__init__(message, *args)
        self.origin = origin

    def __str__(self) -> str:
        text = super().__str__()
        return f"{text} [{self.origin}]" if self.origin else text


class ConfigError(SylvanError, ValueError):
    """A configuration file or value (scenario, mission, rig, command-line argument) is invalid.

    Attributes:
        line: for a file that is not YAML, the 1-based line of the problem where PyYAML knows it.
        problem: for a file that is not YAML, PyYAML's words for what is wrong; None otherwise.
    """

    line: int | None = None
    problem: str | None = None


class DataError(SylvanError, ValueError):
    """Recorded data (a dataset, a calibration, a flight log, an image) is missing or malformed."""


class EstimationError(SylvanError, RuntimeError):
    """The estimator or mapper cannot go on with what it was given."""


class DetectionError(SylvanError, ValueError):
    """The detector, its checkpoints, the catalogue or a sighting record is unusable."""


class VehicleError(SylvanError, RuntimeError):
    """The vehicle (MAVLink autopilot or its companion streams) did not do what was asked."""


class LinkError(SylvanError, RuntimeError):
    """The sightings link or the onboard outbox failed (bad packet, full or incompatible store)."""


class StationError(SylvanError, RuntimeError):
    """The base station (its store, review, users or exports) refused or failed an operation."""


class MissionError(SylvanError, ValueError):
    """A mission cannot be planned or flown as given (polygon, waypoints, plan file)."""


class SimulationError(SylvanError, RuntimeError):
    """The simulator or the simulated autopilot cannot start or go on."""
