"""TUM RGB-D trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, seconds and metres.

The pose on each line is ``T_world_body``: the position of the body in the world and its orientation as a
w-last quaternion. Timestamps are read exactly (decimal text to int nanoseconds, no float rounding) and
written as exact decimal seconds, so a Sylvan ``write_tum`` -> ``read_tum`` round trip keeps ``t_ns`` and
positions bit for bit; the rotation goes through a quaternion and keeps ~1e-16.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.datasets.base import (
    DatasetFormatError,
    format_float,
    ns_to_seconds_text,
    parse_float,
    read_text_lines,
    seconds_text_to_ns,
)
from mapping.frames import (
    make_transform,
    quat_wxyz_from_rotation,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    rotation_from_quat_wxyz,
)
from mapping.messages import NavState

TUM_HEADER = "# timestamp(s) tx ty tz qx qy qz qw"


@dataclass(slots=True)
class TumTrajectory:
    """A trajectory as arrays.

    Attributes:
        t_ns: (N,) int64 timestamps, ns.
        positions_xyz: (N, 3) body positions in the world, metres.
        orientations_q_xyzw: (N, 4) body orientations in the world, w-last unit quaternions.
    """

    t_ns: np.ndarray
    positions_xyz: np.ndarray
    orientations_q_xyzw: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        """(N,) timestamps as float seconds (rounded to float64; use ``t_ns`` for exact times)."""
        return self.t_ns.astype(np.float64) * 1e-9

    def to_nav_states(self) -> list[NavState]:
        """One :class:`NavState` per row; velocity is unknown in TUM files and set to NaN."""
        states = []
        for t_ns, position, q_xyzw in zip(
            self.t_ns, self.positions_xyz, self.orientations_q_xyzw, strict=True
        ):
            T = make_transform(rotation_from_quat_wxyz(quat_xyzw_to_wxyz(q_xyzw)), position)
            states.append(NavState(t_ns=int(t_ns), T_world_body=T, velocity_world_mps=np.full(3, np.nan)))
        return states

    @classmethod
    def from_nav_states(cls, states: Iterable[NavState]) -> TumTrajectory:
        """Arrays of the poses of ``states`` (quaternions w-last with w >= 0)."""
        states = list(states)
        t_ns = np.array([state.t_ns for state in states], dtype=np.int64)
        positions = np.array([state.T_world_body[:3, 3] for state in states], dtype=float).reshape(-1, 3)
        quats = np.array(
            [quat_wxyz_to_xyzw(quat_wxyz_from_rotation(state.T_world_body[:3, :3])) for state in states],
            dtype=float,
        ).reshape(-1, 4)
        return cls(t_ns=t_ns, positions_xyz=positions, orientations_q_xyzw=quats)


def read_tum(path: Path | str) -> TumTrajectory:
    """Reads a TUM trajectory file strictly.

    Args:
        path: the text file; ``#`` comment lines and blank lines are skipped; fields split on whitespace
            (commas also accepted).

    Returns:
        The trajectory, in file order.

    Raises:
        DatasetFormatError: naming the file and line on a wrong field count, a bad number, a zero-norm
            quaternion or a timestamp that goes backwards.
    """
    path = Path(path)
    times: list[int] = []
    values: list[list[float]] = []
    for number, line in read_text_lines(path):
        fields = line.replace(",", " ").split()
        if len(fields) != 8:
            raise DatasetFormatError(
                path, f"expected 8 fields (t tx ty tz qx qy qz qw), got {len(fields)}", number
            )
        t_ns = seconds_text_to_ns(fields[0], path, number)
        row = [parse_float(text, path, number) for text in fields[1:]]
        norm = float(np.linalg.norm(row[3:]))
        if not (norm > 1e-6):
            raise DatasetFormatError(path, f"quaternion has norm {norm}", number)
        if times and t_ns < times[-1]:
            raise DatasetFormatError(path, "timestamp goes backwards", number)
        times.append(t_ns)
        values.append(row)
    array = np.array(values, dtype=float).reshape(-1, 7)
    return TumTrajectory(
        t_ns=np.array(times, dtype=np.int64), positions_xyz=array[:, :3], orientations_q_xyzw=array[:, 3:]
    )


def read_tum_states(path: Path | str) -> list[NavState]:
    """Reads a TUM file as :class:`NavState` (``T_world_body``; velocity NaN, biases zero)."""
    return read_tum(path).to_nav_states()


def write_tum(path: Path | str, trajectory: TumTrajectory | Iterable[NavState]) -> None:
    """Writes a TUM trajectory file (exact decimal seconds, shortest round-trip floats).

    Args:
        path: the output file (parent folders are created).
        trajectory: a :class:`TumTrajectory` or :class:`NavState` whose ``T_world_body`` are written.
    """
    if not isinstance(trajectory, TumTrajectory):
        trajectory = TumTrajectory.from_nav_states(trajectory)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [TUM_HEADER]
    for t_ns, position, q_xyzw in zip(
        trajectory.t_ns, trajectory.positions_xyz, trajectory.orientations_q_xyzw, strict=True
    ):
        numbers = " ".join(format_float(value) for value in (*position, *q_xyzw))
        lines.append(f"{ns_to_seconds_text(int(t_ns))} {numbers}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
