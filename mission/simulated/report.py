"""The flight report: ``report.json`` (figures for machines) and ``report.md`` with images (for a person).

Images: the estimated and true trajectories over the true map (obstacles at flight height as discs) and over
the estimated occupancy grid; the estimator's position error over time. Figures: collisions, waypoints
(total, reachable on the true map, reached), path length flown (true, horizontal) against the A* reference,
ATE RMSE (estimate vs truth in the same ENU frame, no alignment: the error the planner actually flew on),
coverage (share of the survey polygon within half a line spacing of the true track during the survey).
With the embedded station: the sightings over the true specimens on the map, and their section
(:mod:`mission.simulated.sightings_report`); report.json gains a ``sightings`` object (null without the
station). A flight with an injected fault (:mod:`mission.simulated.faults`) names it and what the flight did
in ``fault`` and ``fault_reaction`` (:mod:`mission.simulated.fault_reaction`; both null without a fault) and
in a line of report.md.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from matplotlib.path import Path as PolygonPath  # noqa: E402
from scipy.ndimage import distance_transform_edt  # noqa: E402

from mission.simulated.sightings_report import SightingsSummary, draw_sightings, markdown_lines  # noqa: E402

logger = logging.getLogger(__name__)


@dataclass
class FlightSummary:
    """The fields of report.json (stable names: outside checks read them)."""

    collisions: int
    waypoints_total: int
    waypoints_reached: int
    path_length_m: float
    astar_length_m: float
    ate_rmse_m: float
    duration_s: float
    waypoints_reachable: int = 0
    waypoints_unreachable_reported: int = 0
    path_ratio: float | None = None
    astar_all_waypoints_m: float = 0.0
    coverage_fraction: float = 0.0
    failsafe: str | None = None
    completed: bool = False
    crashed: bool = False
    seed: int | None = None
    altitude_agl_m: float = 0.0
    planner_ms_median: float = 0.0
    cycle_ms_median: float = 0.0
    mission_speed_mps: float = 0.0
    mean_speed_mps: float = 0.0  # true horizontal speed, mean over the transit and survey phases
    slowed_by_unseen_fraction: float = (
        0.0  # of a map navigator's cycles: the unseen space ahead set the speed
    )
    collision_details: list[dict] = field(default_factory=list)
    unreachable: list[list] = field(default_factory=list)
    sightings: dict | None = None  # SightingsSummary.to_dict(); None when flown without the station
    individuals: dict | None = None  # mission.simulated.individuals_report; None without the station
    fault: dict | None = None  # the injected fault (mission.simulated.faults.FaultSpec.to_dict); None: none
    fault_reaction: dict | None = None  # what the flight did about it (mission.simulated.fault_reaction)


def coverage_fraction(
    polygon_xy: np.ndarray, track_xy: np.ndarray, half_width_m: float, cell_m: float = 0.5
) -> float:
    """Share of the polygon within ``half_width_m`` of the track (rasterised at ``cell_m``)."""
    polygon = np.asarray(polygon_xy, float)
    track = np.asarray(track_xy, float).reshape(-1, 2)
    if len(track) == 0:
        return 0.0
    lo, hi = polygon.min(axis=0) - half_width_m, polygon.max(axis=0) + half_width_m
    nx, ny = (np.ceil((hi - lo) / cell_m).astype(int)) + 1
    xs, ys = lo[0] + np.arange(nx) * cell_m, lo[1] + np.arange(ny) * cell_m
    gx, gy = np.meshgrid(xs, ys)
    inside = PolygonPath(polygon).contains_points(np.c_[gx.ravel(), gy.ravel()]).reshape(gy.shape)
    visited = np.ones_like(inside)
    cols = np.clip(np.round((track[:, 0] - lo[0]) / cell_m).astype(int), 0, nx - 1)
    rows = np.clip(np.round((track[:, 1] - lo[1]) / cell_m).astype(int), 0, ny - 1)
    visited[rows, cols] = False
    distance = distance_transform_edt(visited) * cell_m
    return float(np.mean(distance[inside] <= half_width_m)) if inside.any() else 0.0


def write_report(
    directory: str | Path,
    summary: FlightSummary,
    estimated_xyz: np.ndarray,
    true_xyz: np.ndarray,
    times_s: np.ndarray,
    waypoints_xy: np.ndarray,
    polygon_xy: np.ndarray,
    obstacles: list,
    grid=None,
    reached: list[str] | None = None,
    true_view=None,
    heights=None,
    sightings: SightingsSummary | None = None,
    odometry_xyz: np.ndarray | None = None,
    figures: bool = True,
) -> Path:
    """Writes report.json, report.md and (with ``figures``) the PNGs into ``directory``; returns the markdown
    path.

    ``grid`` is in the estimator's odometry frame; ``odometry_xyz``, the estimated trajectory in that frame,
    is drawn over it (the world-frame trajectories differ from it by the GPS corrections).
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    if sightings is not None:
        summary.sightings = sightings.to_dict()
        summary.individuals = summary.sightings.pop("individuals")
    (out / "report.json").write_text(json.dumps(asdict(summary), indent=2, default=float))
    est = np.asarray(estimated_xyz, float).reshape(-1, 3)
    true = np.asarray(true_xyz, float).reshape(-1, 3)
    wps = np.asarray(waypoints_xy, float).reshape(-1, 2)
    poly = np.asarray(polygon_xy, float)
    if figures:
        _write_figures(
            out,
            summary,
            est,
            true,
            times_s,
            wps,
            poly,
            obstacles,
            grid,
            reached,
            true_view,
            heights,
            odometry_xyz,
            sightings,
        )

    ratio = f"{summary.path_ratio:.2f}" if summary.path_ratio else "n/a"
    lines = [
        "# Sylvan survey flight",
        "",
        f"- completed: **{summary.completed}**"
        + (f" (failsafe: {summary.failsafe})" if summary.failsafe else ""),
        f"- collisions: **{summary.collisions}**",
        f"- waypoints: {summary.waypoints_reached} reached of {summary.waypoints_total} "
        f"({summary.waypoints_reachable} reachable on the true map, "
        f"{summary.waypoints_unreachable_reported} reported unreachable by the planner)",
        f"- path flown (true, horizontal, airborne): {summary.path_length_m:.1f} m; A* on the true map "
        f"through the same waypoints: {summary.astar_length_m:.1f} m (ratio {ratio}); through every "
        f"reachable waypoint: {summary.astar_all_waypoints_m:.1f} m",
        f"- coverage of the survey area: {100 * summary.coverage_fraction:.0f} %",
        f"- estimator position error (RMSE, no alignment): {summary.ate_rmse_m:.2f} m",
        f"- duration: {summary.duration_s:.1f} s at {summary.altitude_agl_m:.1f} m above the ground",
        f"- planner + follower: {summary.planner_ms_median:.2f} ms median per cycle; whole cycle "
        f"{summary.cycle_ms_median:.0f} ms",
        f"- speed: mission {summary.mission_speed_mps:.1f} m/s, mean {summary.mean_speed_mps:.1f} m/s while "
        f"surveying; space the map had not seen ahead held it down "
        f"{100 * summary.slowed_by_unseen_fraction:.0f} % of the time",
        "",
    ]
    if summary.fault is not None:
        reaction = summary.fault_reaction or {}
        verdict = "as documented" if reaction.get("as_documented") else "NOT as documented"
        lines[-1:-1] = [
            f"- fault: **{summary.fault['kind']}** at {summary.fault['start_s']:.1f} s after take-off for "
            f"{summary.fault['duration_s']:.1f} s; reaction ({verdict}): {reaction.get('reaction', 'n/a')}; "
            f"expected: {reaction.get('expected', 'n/a')}",
        ]
    if figures:
        lines += ["![true map](trajectory_true_map.png)", ""]
    if figures and grid is not None:
        lines += ["![occupancy grid](trajectory_occupancy.png)", ""]
    if figures and (out / "estimator_error.png").exists():
        lines += ["![estimator error](estimator_error.png)", ""]
    lines += markdown_lines(sightings)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _write_figures(
    out,
    summary,
    est,
    true,
    times_s,
    wps,
    poly,
    obstacles,
    grid,
    reached,
    true_view,
    heights,
    odometry_xyz,
    sightings,
) -> None:
    """The report's PNGs: the trajectories over the true map and the occupancy grid, the estimator error."""
    colours = {"reached": "tab:green", "unreachable": "tab:orange", "pending": "tab:grey"}

    def overlay(ax):
        ax.fill(poly[:, 0], poly[:, 1], fill=False, ls="--", color="tab:blue", lw=1, label="survey area")
        for k, (x, y) in enumerate(wps):
            status = reached[k] if reached and k < len(reached) else "pending"
            ax.plot(x, y, "s", ms=4, color=colours.get(status, "k"))
        if len(true):
            ax.plot(true[:, 0], true[:, 1], "-", color="k", lw=1.2, label="true")
        if len(est):
            ax.plot(est[:, 0], est[:, 1], "-", color="tab:red", lw=1.0, label="estimated")
        for c in summary.collision_details:
            ax.plot(*c["position_world_m"][:2], "x", color="magenta", ms=12, mew=3)
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.legend(loc="upper right", fontsize=7)

    fig, ax = plt.subplots(figsize=(7, 7))
    for o in obstacles:
        colour = {"tree": "forestgreen", "rock": "grey", "bush": "olive"}.get(o.kind, "purple")
        ax.add_patch(Circle(o.position_world_m[:2], o.radius_m, color=colour, alpha=0.25, lw=0))
    if true_view is not None:
        # The true obstacles at the flight height, grown by the vehicle radius + margin (what A* avoids).
        r = true_view.resolution_m
        ny, nx = true_view.mask.shape
        c = true_view.corner_xy_m
        shade = np.ma.masked_where(~true_view.mask, np.ones(true_view.mask.shape))
        ax.imshow(
            shade,
            origin="lower",
            extent=[c[0], c[0] + nx * r, c[1], c[1] + ny * r],
            cmap="Greys",
            vmin=0,
            vmax=1.5,
            alpha=0.8,
        )
    if sightings is not None:
        draw_sightings(ax, sightings)
    overlay(ax)
    ax.set_title("trajectories over the true map (grey: obstacles at flight height, inflated)")
    fig.savefig(out / "trajectory_true_map.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    if grid is not None:
        log_odds, origin = grid.to_array()
        fig, ax = plt.subplots(figsize=(7, 7))
        if log_odds.size:
            r = grid.config.resolution_m
            image = np.full(log_odds.shape, 0.5)
            image[log_odds <= grid.config.log_odds_free] = 1.0
            image[grid.inflated_mask(log_odds)] = 0.25
            image[grid.occupied_mask(log_odds)] = 0.0
            extent = [
                origin[0],
                origin[0] + log_odds.shape[1] * r,
                origin[1],
                origin[1] + log_odds.shape[0] * r,
            ]
            ax.imshow(image, origin="lower", extent=extent, cmap="gray", vmin=0, vmax=1)
        overlay(ax)
        if odometry_xyz is not None and len(odometry_xyz):
            odo = np.asarray(odometry_xyz, float).reshape(-1, 3)
            ax.plot(odo[:, 0], odo[:, 1], "-", color="tab:cyan", lw=1.0, label="estimated, map frame")
            ax.legend(loc="upper right", fontsize=7)
        ax.set_title("trajectories over the estimated occupancy grid (odometry frame)")
        fig.savefig(out / "trajectory_occupancy.png", dpi=110, bbox_inches="tight")
        plt.close(fig)

    if len(est) and len(true) == len(est):
        fig, axes = plt.subplots(
            2 if heights is not None else 1, 1, figsize=(7, 5 if heights else 3), squeeze=False
        )
        ax = axes[0, 0]
        error = np.linalg.norm(est - true, axis=1)
        ax.plot(times_s, error, lw=1)
        ax.set_ylabel("position error (m)")
        ax.set_title(f"estimator error (RMSE {summary.ate_rmse_m:.2f} m)")
        if heights is not None:
            t_h, believed, actual = heights
            axes[1, 0].plot(t_h, actual, "k-", lw=1, label="true height above ground")
            axes[1, 0].plot(t_h, believed, "r-", lw=1, label="height the navigator believed")
            axes[1, 0].set_ylabel("m")
            axes[1, 0].legend(fontsize=7)
        axes[-1, 0].set_xlabel("time (s)")
        fig.savefig(out / "estimator_error.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
