"""The report.json ``individuals`` object: the drone's individuals matched against the world's true specimens.

For the report only (the simulator knows where the specimens are; the drone never reads it). Definitions:

- an individual is *matched* to its nearest true specimen when that lies within ``MATCH_M`` (2 m,
  horizontal); an individual with no specimen that near is *false*;
- a specimen *has an individual* when one is matched to it;
- a specimen is *seen from within 15 m* when, at some moment of the true trajectory, it lay inside the
  camera's field of view at most 15 m from the camera (occlusion by trees is not modelled: a specimen
  behind a trunk counts as seen);
- position error: horizontal distance to the nearest specimen, over the individuals whose nearest specimen
  is within ``ATTRIBUTABLE_M`` (5 m: farther, it is no specimen's) and that were first seen 5-25 m from it
  (range from the true camera position at the individual's first detection); its stated 95 % radius
  (``uncertainty_m``) should hold the truth for 95 % of them;
- species correct: a matched individual labelled with its specimen's species, or flagged novel for a
  specimen of a species the drone's catalogue does not hold.
"""

from __future__ import annotations

import math

import numpy as np

from detection.runtime.sighting import SightingMetadata
from mapping.calibration import StereoRig
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState

MATCH_M = 2.0
ATTRIBUTABLE_M = 5.0
SEEN_WITHIN_M = 15.0
FIRST_SEEN_RANGE_M = (5.0, 25.0)


def seen_within(
    specimens_world_m: np.ndarray, truth: list[NavState], rig: StereoRig, range_m: float = SEEN_WITHIN_M
) -> np.ndarray:
    """(S,) bool: a specimen centre lay in cam0's image, at most ``range_m`` away, at some truth state."""
    cam = rig.cam0
    seen = np.zeros(len(specimens_world_m), bool)
    for state in truth:
        T_cam_world = np.linalg.inv(state.T_world_body @ cam.T_body_cam)
        p = (T_cam_world[:3, :3] @ specimens_world_m.T).T + T_cam_world[:3, 3]
        z = p[:, 2]
        ahead = (z > 0.3) & (np.linalg.norm(p, axis=1) <= range_m)
        u = cam.fx_px * p[:, 0] / np.maximum(z, 1e-6) + cam.cx_px
        v = cam.fy_px * p[:, 1] / np.maximum(z, 1e-6) + cam.cy_px
        seen |= ahead & (u >= 0) & (u < cam.width_px) & (v >= 0) & (v < cam.height_px)
    return seen


def _camera_position_at(truth: list[NavState], rig: StereoRig, t_ns: int) -> np.ndarray | None:
    if not truth:
        return None
    times = np.array([s.t_ns for s in truth])
    k = int(np.clip(np.searchsorted(times, t_ns), 0, len(truth) - 1))
    return (truth[k].T_world_body @ rig.cam0.T_body_cam)[:3, 3]


def summarise_individuals(
    individuals: list[SightingMetadata],
    specimens: list,
    home: LocalTangentPlane,
    catalogue_species: set[str],
    truth: list[NavState],
    rig: StereoRig,
) -> dict:
    """The ``individuals`` object (see the module docstring for every definition).

    Args:
        individuals: each individual's latest state (its first record with its updates applied).
        specimens: the world's specimen objects (``species_id``, ``position_world_m`` of the base, ENU m,
            ``height_m``).
        home: the tangent plane of the ENU frame.
        catalogue_species: species ids the drone's catalogue knows.
        truth: the true trajectory (body in world).
        rig: the stereo rig (cam0's intrinsics and mounting).
    """
    base = np.array([o.position_world_m for o in specimens], float).reshape(-1, 3)
    centres = base + np.array([[0.0, 0.0, o.height_m / 2] for o in specimens]).reshape(-1, 3)
    seen = seen_within(centres, truth, rig) if len(base) else np.zeros(0, bool)
    has_individual = np.zeros(len(base), bool)
    matched = correct = false = 0
    errors, inside = [], []
    for ind in individuals:
        p = home.to_enu(ind.lat_deg, ind.lon_deg, ind.alt_m)
        if not len(base):
            false += 1
            continue
        d = np.linalg.norm(base[:, :2] - p[:2], axis=1)
        k = int(np.argmin(d))
        if d[k] <= MATCH_M:
            matched += 1
            has_individual[k] = True
            species = specimens[k].species_id
            known = species in catalogue_species
            correct += int((not ind.novel and ind.species_id == species) if known else ind.novel)
        else:
            false += 1
        camera = _camera_position_at(truth, rig, ind.first_seen_t_ns or ind.t_ns)
        first_range = math.inf if camera is None else float(np.linalg.norm(centres[k] - camera))
        if d[k] <= ATTRIBUTABLE_M and FIRST_SEEN_RANGE_M[0] <= first_range <= FIRST_SEEN_RANGE_M[1]:
            errors.append(float(d[k]))
            inside.append(float(d[k]) <= ind.uncertainty_m)
    return {
        "count": len(individuals),
        "specimens_in_world": len(base),
        "specimens_with_individual": int(has_individual.sum()),
        "false_count": false,
        "species_correct_fraction": correct / matched if matched else None,
        "position_error_median_m": float(np.median(errors)) if errors else None,
        "position_error_p95_m": float(np.percentile(errors, 95)) if errors else None,
        "within_stated_95_radius_fraction": float(np.mean(inside)) if inside else None,
        "specimens_seen_within_15m": int(seen.sum()),
        "seen_within_15m_with_individual": int((seen & has_individual).sum()),
        "matched_count": matched,
        "position_error_count": len(errors),
    }
