"""The environment's vehicle: a kinematic point at the flight height, and its swept collision check.

Why kinematic (no quadrotor dynamics, no controller, no estimator): the environment's throughput target
(>= 20 steps/s on 2 cores, ``bench/rl_env_speed.py``); a closed-loop quadrotor step of one simulated second
costs about as much as a whole episode here. The vehicle moves exactly as commanded, level, at
:data:`~mission.simulated.learning.dataset.FLIGHT_ALTITUDE_AGL_M` above the terrain.

A step's motion is cut into sub-steps of at most :data:`MAX_SUBSTEP_M`; at each sub-step the vehicle (a
disc of the vehicle radius in the horizontal plane) is tested against

* the static obstacles, each as a disc at the ground: a tree's trunk (``ground_radius_m``: the canopy above
  the flight height is flown under), a rock or bush only when as tall as the flight height less the vehicle
  radius (its ``radius_m``), as :func:`mission.simulated.navigator_bench.blind_line_hits` counts them;
* the walking animals' footprints (``world.animal_poses``) at the sub-step's own simulated time, an animal
  lower than the flight height less the vehicle radius being flown over.

Frames: world ENU metres; yaw counter-clockwise from east, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.frames import wrap_angle

MAX_SUBSTEP_M = 0.1
TURN_RAD = np.radians(45.0)  # the discrete turn, and the continuous yaw rate's full scale per second
KINDS = ("tree", "rock", "bush", "animal")


@dataclass(frozen=True, slots=True)
class Motion:
    """One step's sub-steps (K >= 1): where the vehicle is after each, its yaw, and when (seconds after the
    step's start). The last sub-step ends the step."""

    xy_m: np.ndarray  # (K, 2)
    yaw_rad: np.ndarray  # (K,)
    t_s: np.ndarray  # (K,)


def discrete_motion(
    xy_m, yaw_rad: float, action: int, speed_mps: float, step_s: float, max_substep_m: float = MAX_SUBSTEP_M
) -> Motion:
    """Action 0 flies straight on, 1 turns +45 deg (left) first, 2 turns -45 deg first; each then flies
    ``speed_mps * step_s`` metres along the new heading (the turn takes no time)."""
    heading = wrap_angle(yaw_rad + (0.0, TURN_RAD, -TURN_RAD)[int(action)])
    distance = speed_mps * step_s
    n = max(1, int(np.ceil(distance / max_substep_m - 1e-9)))
    fraction = np.arange(1, n + 1) / n
    direction = np.array([np.cos(heading), np.sin(heading)])
    xy = np.asarray(xy_m, dtype=float)[None, :] + (fraction * distance)[:, None] * direction[None, :]
    return Motion(xy, np.full(n, heading), fraction * step_s)


def continuous_motion(
    xy_m,
    yaw_rad: float,
    forward: float,
    yaw_rate: float,
    speed_mps: float,
    step_s: float,
    max_substep_m: float = MAX_SUBSTEP_M,
) -> Motion:
    """``forward`` in [-1, 1] maps to a speed of 0 to ``speed_mps``; ``yaw_rate`` in [-1, 1] is a fraction of
    45 deg/s (positive: left). Both are held over ``step_s``, integrated exactly per sub-step (mid-point
    heading; the sub-steps are at most ``max_substep_m`` long and turn at most 4.5 degrees)."""
    speed = 0.5 * (float(forward) + 1.0) * speed_mps
    rate = float(yaw_rate) * TURN_RAD
    n = max(1, int(np.ceil(speed * step_s / max_substep_m - 1e-9)), int(np.ceil(abs(rate) * step_s / 0.0785)))
    dt = step_s / n
    k = np.arange(1, n + 1)
    yaw_mid = yaw_rad + rate * (k - 0.5) * dt
    steps = speed * dt * np.column_stack([np.cos(yaw_mid), np.sin(yaw_mid)])
    xy = np.asarray(xy_m, dtype=float)[None, :] + np.cumsum(steps, axis=0)
    yaw = (yaw_rad + rate * k * dt + np.pi) % (2.0 * np.pi) - np.pi
    return Motion(xy, yaw, k * dt)


def turn_motion(xy_m, yaw_rad: float, angle_rad: float, step_s: float, substeps: int = 10) -> Motion:
    """A turn by ``angle_rad`` (left +) where the vehicle stands, spread evenly over ``step_s``."""
    k = np.arange(1, substeps + 1)
    xy = np.repeat(np.asarray(xy_m, dtype=float)[None, :], substeps, axis=0)
    yaw = (yaw_rad + angle_rad * k / substeps + np.pi) % (2.0 * np.pi) - np.pi
    return Motion(xy, yaw, k * step_s / substeps)


class CollisionModel:
    """The discs one world's vehicle may not touch (see the module docstring).

    Args:
        world: a built :class:`sim.world.World`.
        vehicle_radius_m: the vehicle's radius (``scenario.vehicle.radius_m``).
        altitude_agl_m: the flight height above the terrain.
    """

    def __init__(self, world, vehicle_radius_m: float, altitude_agl_m: float) -> None:
        self.world = world
        self.vehicle_radius_m = float(vehicle_radius_m)
        lowest_m = float(altitude_agl_m) - self.vehicle_radius_m  # the vehicle's underside
        centres, radii, kinds = [], [], []
        for o in world.obstacles():
            if o.kind == "tree":
                radius = o.ground_radius_m if o.ground_radius_m is not None else o.radius_m
            elif o.kind in ("rock", "bush") and o.height_m >= lowest_m:
                radius = o.radius_m
            else:
                continue  # low rocks and bushes are flown over (the suite worlds hold no specimens)
            centres.append(o.position_world_m[:2])
            radii.append(radius)
            kinds.append(o.kind)
        self.static_xy_m = np.array(centres, dtype=float).reshape(-1, 2)
        self.static_radius_m = np.array(radii, dtype=float)  # the obstacle's own disc, without the vehicle
        self.static_kind = np.array(kinds, dtype=object)
        animals = [a for a in getattr(world, "animals", None) or [] if a.shape.height_m >= lowest_m]
        self._animals = animals
        self.animal_radius_m = np.array([a.shape.footprint_radius_m for a in animals], dtype=float)
        self.animal_speed_mps = np.array([a.path.speed_mps for a in animals], dtype=float)

    @property
    def moving(self) -> bool:
        """Whether any animal is tall enough to be hit."""
        return bool(self._animals)

    def animal_xy_m(self, t_ns: int, which: np.ndarray | None = None) -> np.ndarray:
        """(M, 2) the hittable animals' footprint centres at ``t_ns`` (``which``: only those indices; moves
        nothing: the same pure function of time as ``world.animal_poses``)."""
        chosen = range(len(self._animals)) if which is None else which
        points = [self._animals[int(k)].path.pose_at(int(t_ns))[0] for k in chosen]
        return np.array(points, dtype=float).reshape(-1, 2)

    def first_contact(self, xy_m: np.ndarray, t_ns=None, margin_m: float = 0.0) -> tuple[int, str] | None:
        """The first of the points the vehicle touches something at, and what.

        Args:
            xy_m: (K, 2) vehicle positions in order (the sub-steps).
            t_ns: the animals' time: (K,) one per point (animals moving along), an int (animals held where
                they are then), or None (static obstacles only).
            margin_m: extra clearance demanded (0: touching).

        Returns:
            (index of the first touching point, its kind: "tree", "rock", "bush" or "animal"), or None. On a
            static obstacle and an animal at the same point, the static one.
        """
        xy_m = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        first, kind = len(xy_m), None
        if len(self.static_radius_m):
            reach = self.static_radius_m + self.vehicle_radius_m + margin_m
            depth = reach[None, :] - np.linalg.norm(xy_m[:, None, :] - self.static_xy_m[None, :, :], axis=2)
            hit = np.flatnonzero((depth > 0.0).any(axis=1))
            if hit.size:
                first = int(hit[0])
                kind = str(self.static_kind[int(np.argmax(depth[first]))])
        if t_ns is not None and self.moving and first > 0:
            reach = self.animal_radius_m + self.vehicle_radius_m + margin_m
            if np.ndim(t_ns) == 0:  # held still: every point against one set of footprints
                animals = self.animal_xy_m(int(t_ns))
                d = np.linalg.norm(xy_m[:first, None, :] - animals[None, :, :], axis=2)
                hit = np.flatnonzero((d < reach[None, :]).any(axis=1))
                if hit.size:
                    return int(hit[0]), "animal"
            else:
                # Only the animals that can get within reach during the sweep are followed sub-step by
                # sub-step (an animal walks at most its speed times the sweep's duration).
                times = np.asarray(t_ns, dtype=np.int64)
                walk_m = self.animal_speed_mps * (times[first - 1] - times[0]) * 1e-9
                at_start = self.animal_xy_m(int(times[0]))
                gap = np.linalg.norm(xy_m[:first, None, :] - at_start[None, :, :], axis=2).min(axis=0)
                near = np.flatnonzero(gap < reach + walk_m + 1e-6)
                for k in range(first if near.size else 0):
                    d = np.linalg.norm(self.animal_xy_m(int(times[k]), near) - xy_m[k][None, :], axis=1)
                    if np.any(d < reach[near]):
                        return k, "animal"
        return None if kind is None else (first, kind)
