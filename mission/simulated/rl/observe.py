"""What the environment's vehicle sees: the depth image (rendered or stereo-matched), grey and RGB.

Depth, as the observation holds it: ``min(z, max_range_m) / max_range_m`` with ``z`` along the left
camera's optical axis (the flight camera's rig, pitched down as on the drone), float32 in [0, 1]. 1.0 means
"no return within range": sky, anything beyond ``max_range_m``, and (stereo) a hole where the matcher gave no
disparity. Holes are unknown, not free; they read as far because a network reading depth as is takes 0 for
"touching", the worst false alarm, and because the matcher's holes at this size are mostly sky and far
texture-poor ground (a near trunk is textured and matched).

* ``render``: the left camera's z-buffer at ``depth_hw`` (:meth:`sim.camera.StereoCamera.render_depth`: no
  right image, no segmentation).
* ``stereo``: the pair rendered at ``stereo_render_scale`` times ``depth_hw``, matched by
  :class:`mapping.disparity.StereoMatcher` with the obstacle mapper's settings
  (:data:`mapping.obstacle_map.FAST_DISPARITY`), ``z = f B / d``, and each block of the matched image
  brought down to one pixel by its nearest valid depth (a block with no valid pixel is a hole).
"""

from __future__ import annotations

import cv2
import numpy as np

from mapping.disparity import StereoMatcher
from mapping.features import to_grey
from mapping.obstacle_map import FAST_DISPARITY
from sim.camera import StereoCamera


class DepthEye:
    """Renders one world's observations for one config.

    Args:
        scenario: the world's scenario (its camera rig: field of view, baseline, mount, pitch).
        world: the built world.
        depth_hw: (height, width) of the observed images.
        max_range_m: the depth's clip and scale.
        depth_source: "render" or "stereo".
        stereo_render_scale: the stereo pair's size over ``depth_hw``.
    """

    def __init__(
        self, scenario, world, depth_hw, max_range_m: float, depth_source: str, stereo_render_scale: int
    ) -> None:
        height, width = (int(v) for v in depth_hw)
        self.hw = (height, width)
        self.max_range_m = float(max_range_m)
        self.stereo = depth_source == "stereo"
        scale = int(stereo_render_scale) if self.stereo else 1
        config = scenario.camera.model_copy(
            update={"width_px": width * scale, "height_px": height * scale, "parallel_right_image": False}
        )
        self.camera = StereoCamera(config, world)
        self._matcher = StereoMatcher(FAST_DISPARITY) if self.stereo else None
        self.rgb = np.zeros((height, width, 3), np.uint8)  # the last rendered left image, at depth_hw

    def observe(self, T_world_body: np.ndarray) -> np.ndarray:
        """The depth observation (1, H, W) float32 in [0, 1] from the body pose; keeps the left RGB image."""
        if not self.stereo:
            z_m, rgb = self.camera.render_depth(T_world_body)
        else:
            pair = self.camera.render(T_world_body, right=True)
            z_m, rgb = self._stereo_depth_m(pair.image_left, pair.image_right), pair.image_left
            rgb = cv2.resize(rgb, self.hw[::-1], interpolation=cv2.INTER_AREA)
        self.rgb = rgb
        depth = np.minimum(np.nan_to_num(z_m, nan=np.inf), self.max_range_m) / self.max_range_m
        return depth.astype(np.float32)[None, :, :]

    def grey(self) -> np.ndarray:
        """The last left image in grey, (1, H, W) uint8."""
        return np.ascontiguousarray(to_grey(self.rgb))[None, :, :].copy()

    def _stereo_depth_m(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        disparity, scale = self._matcher.compute_native(left, right)
        rig = self.camera.rig
        f_px = rig.cam0.fx_px / scale  # focal length at the matched size
        baseline_m = float(np.linalg.norm(rig.cam1.T_body_cam[:3, 3] - rig.cam0.T_body_cam[:3, 3]))
        with np.errstate(divide="ignore", invalid="ignore"):
            z_m = np.where(disparity > 0, f_px * baseline_m / disparity, np.nan)
        height, width = self.hw
        by, bx = z_m.shape[0] // height, z_m.shape[1] // width
        blocks = z_m[: by * height, : bx * width].reshape(height, by, width, bx)
        valid = np.isfinite(blocks)
        nearest = np.where(valid, blocks, np.inf).min(axis=(1, 3))
        return nearest.astype(np.float32)  # inf where the block is a hole

    def close(self) -> None:
        self.camera.close()
