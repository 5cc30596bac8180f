"""What the environment's vehicle sees: the depth image (rendered or stereo-matched), grey and RGB.

Depth, as the observation holds it: ``min(z, max_range_m) / max_range_m`` with ``z`` along the left
camera's optical axis (the flight camera's rig, pitched down as on the drone), float32 in [0, 1], made by
:func:`mission.onboard.learned.depth_dqn.depth_observation`, the function the ``dqn_contrastive`` navigator
reads its own depth through. 1.0 means "no return within range": sky, anything beyond ``max_range_m``, and
(stereo) a hole where the matcher gave no disparity. Holes are unknown, not free; they read as far (the
navigator's convention) because a network reading depth as is takes 0 for "touching", the worst false alarm,
and the matcher's holes are mostly sky and far texture-poor ground (a near trunk is textured and matched).

* ``render``: the left camera's z-buffer at ``depth_hw`` (:meth:`sim.camera.StereoCamera.render_depth`: no
  right image, no segmentation).
* ``stereo``: the pair rendered at ``stereo_render_scale`` times ``depth_hw`` (the flight camera's 320 x 240
  for 80 x 60), turned into depth by :func:`mapping.stereo_depth.depth_from_stereo` with the obstacle mapper's
  matcher settings (:data:`mapping.obstacle_map.FAST_DISPARITY`) and shrunk to ``depth_hw`` block by block to
  each block's nearest return (:func:`~mission.onboard.learned.depth_dqn.depth_observation`), exactly as the
  navigator does on the drone's frames.
"""

from __future__ import annotations

import cv2
import numpy as np

from mapping.disparity import StereoMatcher
from mapping.features import to_grey
from mapping.obstacle_map import FAST_DISPARITY
from mapping.stereo_depth import depth_from_stereo
from mission.onboard.learned.depth_dqn import depth_observation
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
            _, left = self.camera.render_depth(T_world_body)  # the left image without its segmentation
            right = self.camera.render_right(T_world_body)
            z_m = depth_from_stereo(self._matcher, self.camera.rig, left, right)
            rgb = cv2.resize(left, self.hw[::-1], interpolation=cv2.INTER_AREA)
        self.rgb = rgb
        return depth_observation(z_m, self.hw, self.max_range_m)

    def grey(self) -> np.ndarray:
        """The last left image in grey, (1, H, W) uint8."""
        return np.ascontiguousarray(to_grey(self.rgb))[None, :, :].copy()

    def close(self) -> None:
        self.camera.close()
