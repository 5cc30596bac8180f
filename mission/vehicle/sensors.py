"""MAVLink sensor messages as Sylvan sensor messages (HIGHRES_IMU / RAW_IMU -> ImuSample, GPS_RAW_INT ->
GpsFix), converted from FRD / NED to body FLU / WGS84 here, with :mod:`mapping.frames`.

Time: ``time_usec`` of the message becomes ``t_ns`` (x 1000). ArduPilot stamps these messages with its boot
time, the simulated autopilot with simulated time: one clock with its camera stream.
"""

from __future__ import annotations

from mapping.frames import frd_to_flu
from mapping.messages import GpsFix, ImuSample

MILLI_G_MPS2 = 9.80665e-3  # RAW_IMU accelerations are milli-g (ArduPilot scales it like SCALED_IMU)
GPS_FIX_3D = 3


def imu_from_highres(msg) -> ImuSample:
    """HIGHRES_IMU (body FRD, m/s^2 and rad/s) as an :class:`ImuSample` in body FLU."""
    return ImuSample(
        int(msg.time_usec) * 1000,
        frd_to_flu([msg.xgyro, msg.ygyro, msg.zgyro]),
        frd_to_flu([msg.xacc, msg.yacc, msg.zacc]),
    )


def imu_from_raw(msg) -> ImuSample:
    """RAW_IMU (milli-g, milli-rad/s, body FRD) as an :class:`ImuSample` in body FLU, SI units."""
    accel = [msg.xacc * MILLI_G_MPS2, msg.yacc * MILLI_G_MPS2, msg.zacc * MILLI_G_MPS2]
    gyro = [msg.xgyro * 1e-3, msg.ygyro * 1e-3, msg.zgyro * 1e-3]
    return ImuSample(int(msg.time_usec) * 1000, frd_to_flu(gyro), frd_to_flu(accel))


def gps_fix_from_raw(msg) -> GpsFix | None:
    """GPS_RAW_INT as a :class:`GpsFix`; None without a 3D fix.

    Accuracies are the MAVLink 2 ``h_acc`` / ``v_acc`` (mm) when the receiver sends them, else ``eph`` /
    ``epv`` taken as centimetres (HDOP x 1 m: a rough stand-in). The altitude is ``alt_ellipsoid`` when
    present (GpsFix altitudes are above the ellipsoid), else ``alt`` (above mean sea level). GPS_RAW_INT
    has no vertical velocity, so ``velocity_enu_mps`` is None: the EKF then fuses the position only (a
    horizontal velocity with a made-up vertical would be fused as a measurement of zero climb).
    """
    if msg.fix_type < GPS_FIX_3D:
        return None
    h_acc, v_acc = getattr(msg, "h_acc", 0), getattr(msg, "v_acc", 0)
    eph = msg.eph if msg.eph not in (0, 65535) else 999
    epv = msg.epv if msg.epv not in (0, 65535) else 999
    horizontal = h_acc * 1e-3 if h_acc else eph * 1e-2
    vertical = v_acc * 1e-3 if v_acc else epv * 1e-2
    alt_ellipsoid = getattr(msg, "alt_ellipsoid", 0)
    altitude_m = (alt_ellipsoid if alt_ellipsoid else msg.alt) * 1e-3
    return GpsFix(
        int(msg.time_usec) * 1000,
        msg.lat * 1e-7,
        msg.lon * 1e-7,
        altitude_m,
        horizontal_accuracy_m=max(horizontal, 1e-3),
        vertical_accuracy_m=max(vertical, 1e-3),
        velocity_enu_mps=None,
        num_satellites=int(msg.satellites_visible) if msg.satellites_visible != 255 else 0,
    )
