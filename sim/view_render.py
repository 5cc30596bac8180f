"""One pinhole view of a :class:`~sim.world.World`, rendered with pybullet's TinyRenderer (headless, CPU).

The one place a simulated camera meets ``getCameraImage``: the stereo camera (:mod:`sim.camera`) and the
detection dataset's labelled views both render through :func:`render_view`, so both cull the same way
(:meth:`World.show_only_visible`), read the terrain tiles as the terrain in segmentation images and turn the
depth buffer into metres the same way.

Frames: world ENU, metres; the camera pose in the OpenCV optical frame (x right, y down, z forward).
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from mapping.calibration import PinholeCamera
from sim.world import World

# TinyRenderer clears the depth buffer to just below the far plane: depths this close to it are sky.
_SKY_FRACTION_OF_FAR = 1.0 - 1e-3


def render_view(
    world: World,
    T_world_cam: np.ndarray,
    camera: PinholeCamera,
    near_m: float,
    far_m: float,
    *,
    segmentation: bool = True,
    cull: bool = True,
    **light,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Renders ``world`` from ``camera`` at ``T_world_cam``.

    Args:
        world: the world (its pybullet client renders).
        T_world_cam: 4x4 pose of the camera (optical frame) in the world.
        camera: the intrinsics (``width_px``, ``height_px``, ``fx_px``, ``fy_px``; distortion ignored).
        near_m, far_m: the clip planes, metres.
        segmentation: also render the segmentation (False is cheaper; sky is then only the far plane).
        cull: hide what lies outside the view first (:meth:`World.show_only_visible`; the same pixels);
            False shows everything (:meth:`World.show_all`).
        **light: ``getCameraImage``'s light arguments (``lightDirection``, ``lightColor``, ...).

    Returns:
        (rgb, z_m, seg): RGB uint8 (H, W, 3); float64 (H, W) z along the optical axis, metres, inf where
        nothing was hit; int32 (H, W) pybullet body ids (the terrain's id for its tiles, -1 sky), or None
        without ``segmentation``.
    """
    w, h = camera.width_px, camera.height_px
    tan_half_h, tan_half_v = (w / 2.0) / camera.fx_px, (h / 2.0) / camera.fy_px
    if cull:
        world.show_only_visible(T_world_cam, tan_half_h, tan_half_v, near_m, far_m)
    else:
        world.show_all()
    eye = T_world_cam[:3, 3]
    view = p.computeViewMatrix(
        eye.tolist(), (eye + T_world_cam[:3, 2]).tolist(), (-T_world_cam[:3, 1]).tolist()
    )
    projection = p.computeProjectionMatrixFOV(math.degrees(2.0 * math.atan(tan_half_v)), w / h, near_m, far_m)
    _, _, rgba, depth, seg = p.getCameraImage(
        w,
        h,
        view,
        projection,
        shadow=0,
        renderer=p.ER_TINY_RENDERER,
        flags=0 if segmentation else p.ER_NO_SEGMENTATION_MASK,
        physicsClientId=world.client_id,
        **light,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()
    ids = world.segmentation_ids(np.array(seg, dtype=np.int32).reshape(h, w)) if segmentation else None
    d = np.asarray(depth, dtype=np.float64).reshape(h, w)
    z_m = far_m * near_m / (far_m - (far_m - near_m) * d)
    sky = z_m >= far_m * _SKY_FRACTION_OF_FAR
    if ids is not None:
        sky |= ids < 0
    z_m[sky] = np.inf
    return rgb, z_m, ids
