"""A rectified stereo camera rendered with pybullet's TinyRenderer (headless, CPU).

cam0 is the left camera; cam1 sits ``baseline_m`` along cam0's optical x axis (to the right) with the same
orientation, so the pair is rectified with zero distortion. The rig hangs on the body (FLU) at
``mount_position_m``, pitched down by ``pitch_down_deg``.

Pixel convention (OpenCV): pixel (0, 0) is the centre of the top-left pixel and ``fx = fy = (W / 2) /
tan(hfov / 2)``. TinyRenderer samples each pixel at its corner rather than its centre and then flips the rows,
so the principal point of its images is ``(W / 2, H / 2 - 1)``, not the ideal ``((W - 1) / 2, (H - 1) / 2)``:
measured with sphere markers (mean offset 0.46 px right and 0.49 px up of the ideal, std 0.1 px, at 160x120,
320x240 and 640x480) and checked in tests/sim/test_camera.py.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from mapping.calibration import PinholeCamera, StereoRig
from mapping.frames import R_FLU_OPTICAL, make_transform
from sim.render_worker import RightImageWorker
from sim.view_render import render_view
from sim.world import World
from sim.world_config import WorldConfig

logger = logging.getLogger(__name__)


class StereoCameraConfig(BaseModel):
    """Stereo camera settings (pixels, degrees, metres, Hz)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width_px: int = Field(640, ge=16, le=4096)
    height_px: int = Field(480, ge=16, le=4096)
    hfov_deg: float = Field(90.0, gt=10.0, lt=170.0)
    baseline_m: float = Field(0.12, gt=0.0, le=2.0)
    rate_hz: float = Field(10.0, ge=10.0, le=20.0)
    mount_position_m: tuple[float, float, float] = (0.1, 0.0, 0.0)
    pitch_down_deg: float = Field(15.0, ge=-30.0, le=90.0)
    near_m: float = Field(0.1, gt=0.0)
    far_m: float = Field(100.0, gt=0.0)
    # Render the right image in a child process on another core (see sim/render_worker.py).
    parallel_right_image: bool = False

    @model_validator(mode="after")
    def _near_far(self) -> StereoCameraConfig:
        if self.far_m <= self.near_m:
            raise ValueError(f"far_m: {self.far_m} must be larger than near_m {self.near_m}")
        return self


@dataclass(slots=True)
class RenderedStereo:
    """One rendered stereo pair.

    Attributes:
        image_left, image_right: RGB uint8 (H, W, 3).
        depth_left_m: float32 (H, W), z along cam0's optical axis, metres; inf where nothing was hit (sky).
        segmentation_left: int32 (H, W), pybullet body id per pixel of the left image, -1 for sky.
        (Both None when rendered without the truth images.)
    """

    image_left: np.ndarray
    image_right: np.ndarray | None
    depth_left_m: np.ndarray | None
    segmentation_left: np.ndarray | None


def rig_from_config(config: StereoCameraConfig) -> StereoRig:
    """The calibrated :class:`StereoRig` the config describes (cam0 left, rectified, no distortion)."""
    w, h = config.width_px, config.height_px
    f = (w / 2.0) / math.tan(math.radians(config.hfov_deg) / 2.0)
    pitch = math.radians(config.pitch_down_deg)
    # Rotation about body +y (left) by +pitch tips the forward axis down.
    R_pitch = np.array(
        [[math.cos(pitch), 0.0, math.sin(pitch)], [0.0, 1.0, 0.0], [-math.sin(pitch), 0.0, math.cos(pitch)]]
    )
    R_body_cam = R_pitch @ R_FLU_OPTICAL
    x_optical_body = R_body_cam[:, 0]
    mount = np.asarray(config.mount_position_m, dtype=float)
    t0 = mount - 0.5 * config.baseline_m * x_optical_body
    t1 = mount + 0.5 * config.baseline_m * x_optical_body
    cams = [
        PinholeCamera(w, h, f, f, w / 2.0, h / 2.0 - 1.0, np.zeros(4), make_transform(R_body_cam, t))
        for t in (t0, t1)
    ]
    return StereoRig(cams[0], cams[1], rate_hz=config.rate_hz)


class StereoCamera:
    """Renders a :class:`World` from a stereo rig on the body.

    Args:
        config: camera settings.
        world: the world to render (its pybullet client is used).
    """

    def __init__(self, config: StereoCameraConfig, world: World) -> None:
        self.config = config
        self.world = world
        self._rig = rig_from_config(config)
        self._worker = None
        if config.parallel_right_image:
            self._worker = RightImageWorker(
                RightImageRenderer,
                world.config.model_dump_json(),
                world.seed,
                config.model_dump_json(exclude={"parallel_right_image"}),
            )

    @property
    def rig(self) -> StereoRig:
        """The calibration of the rendered images."""
        return self._rig

    def _render(self, T_world_cam: np.ndarray, segmentation: bool):
        c = self.config
        return render_view(
            self.world, T_world_cam, self._rig.cam0, c.near_m, c.far_m, segmentation=segmentation
        )

    def render(self, T_world_body: np.ndarray, right: bool = True, truth: bool = True) -> RenderedStereo:
        """Renders the pair from the body pose.

        Args:
            T_world_body: 4x4 pose of the body (FLU) in the world (ENU).
            right: also render the right image (False leaves ``image_right`` None, halving the cost).
            truth: also return the left depth and segmentation (False leaves them None, ~5 % cheaper).

        Returns:
            The images, the left depth (metres) and the left segmentation (body ids).
        """
        T_world_body = np.asarray(T_world_body, dtype=float)
        if right and self._worker is not None:
            self._worker.submit(T_world_body, self.world.animals_t_ns)
        rgb0, z0_m, seg = self._render(T_world_body @ self._rig.cam0.T_body_cam, segmentation=truth)
        rgb1 = None
        if right:
            rgb1 = self._worker.collect() if self._worker is not None else self.render_right(T_world_body)
        return RenderedStereo(rgb0, rgb1, z0_m.astype(np.float32) if truth else None, seg)

    def render_depth(self, T_world_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The left camera alone, without the right image or the segmentation (the cheapest render).

        Args:
            T_world_body: 4x4 pose of the body (FLU) in the world (ENU).

        Returns:
            (depth, image): float32 (H, W) z along cam0's optical axis, metres (inf for sky: depth at the far
            plane), and the left RGB uint8 (H, W, 3).
        """
        T_world_cam = np.asarray(T_world_body, dtype=float) @ self._rig.cam0.T_body_cam
        rgb, z_m, _ = self._render(T_world_cam, segmentation=False)
        return z_m.astype(np.float32), rgb

    def render_right(self, T_world_body: np.ndarray) -> np.ndarray:
        """The right (cam1) image alone from the body pose: RGB uint8 HxWx3."""
        return self._render(np.asarray(T_world_body, dtype=float) @ self._rig.cam1.T_body_cam, False)[0]

    def close(self) -> None:
        """Stops the right-image worker process, if one was started."""
        if self._worker is not None:
            self._worker.close()
            self._worker = None


class RightImageRenderer:
    """The right camera of a copy of a world, for :class:`sim.render_worker.RightImageWorker`'s child.

    Args:
        world_config_json, seed: the world to build (the same as the parent's: ``World.build`` is
            deterministic).
        camera_config_json: the camera (without ``parallel_right_image``).
    """

    def __init__(self, world_config_json: str, seed: int, camera_config_json: str) -> None:
        self.world = World.build(WorldConfig.model_validate_json(world_config_json), seed)
        self.camera = StereoCamera(StereoCameraConfig.model_validate_json(camera_config_json), self.world)

    def render(self, T_world_body: np.ndarray, t_ns: int) -> np.ndarray:
        """The right image from the body pose, the world's animals where they are at ``t_ns``: RGB uint8
        HxWx3."""
        if self.world.animals:
            self.world.move_animals(t_ns)
        return self.camera.render_right(T_world_body)

    def close(self) -> None:
        self.world.close()


def boxes_from_segmentation(
    seg: np.ndarray, world: World, min_pixels: int = 20
) -> list[tuple[int, str, int, int, int, int, int]]:
    """Detection ground truth: one box per specimen visible in a segmentation image.

    Args:
        seg: int32 (H, W) body ids (``RenderedStereo.segmentation_left``).
        world: the world the ids belong to.
        min_pixels: specimens with fewer visible pixels are left out.

    Returns:
        (object_id, species_id, x0, y0, x1, y1, visible_pixels) per specimen, x/y in pixel columns/rows,
        inclusive bounds, sorted by object id.
    """
    boxes = []
    ids, counts = np.unique(seg, return_counts=True)
    for body_id, count in zip(ids.tolist(), counts.tolist(), strict=True):
        obj = world.object_by_id(body_id)
        if obj is None or obj.kind != "specimen" or count < min_pixels:
            continue
        rows, cols = np.nonzero(seg == body_id)
        boxes.append(
            (
                body_id,
                obj.species_id,
                int(cols.min()),
                int(rows.min()),
                int(cols.max()),
                int(rows.max()),
                count,
            )
        )
    return boxes
