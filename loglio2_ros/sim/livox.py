"""Livox Avia / Mid-360 models: non-repetitive scan patterns, driver tags and the driver's message layouts.

Not a paper section: the paper's recordings are spinning LiDARs; these models let the pipeline run on the
solid-state sensors most FAST-LIO users have. A Livox sweep is a sequence of firing instants ("columns"), each
firing all lines at once along directions that never repeat from one sweep to the next:
- Avia: a Risley-prism rosette, z(t) = (e^{i 2 pi f1 t} + e^{i 2 pi f2 t}) / 2 with counter-rotating,
  incommensurate f1, f2, scaled to the 70.4 x 77.2 deg field of view, six lines with their own phases.
- Mid-360: four lines spinning about z (f_az) while oscillating in elevation (f_el) over -7..52 deg.
Every return carries the driver's tag (bits 0-1 spatial-position noise confidence, 2-3 intensity noise
confidence, 4-5 return number); a small fraction of extra returns in front of real surfaces (dust, adhesion)
is flagged as noise the way the driver flags them.
"""
from dataclasses import dataclass

import numpy as np

from .lidar import LidarModel, register

TAG_RETURN_1 = 0x10        # bits 4-5 = 01: first return of a target
TAG_SPATIAL_NOISE = 0x01   # bits 0-1 = 01: high-confidence noise by spatial position
TAG_INTENSITY_NOISE = 0x04  # bits 2-3 = 01: noise by intensity (dust, rain, fog)

LIVOX_FORMATS = ("pointcloud2", "custom")


@dataclass(frozen=True)
class LivoxModel(LidarModel):
    """A Livox sensor: `n_cols` firing instants per sweep, `n_rings` lines fired together at each.

    pattern: "rosette" (Avia) or "spin" (Mid-360); fov_h_deg / fov_v_deg the rosette's full field of
    view; f1_hz, f2_hz the two prism rates (rosette) or the azimuth / elevation rates (spin);
    noise_return_frac: extra returns per ray flagged as noise.
    """

    pattern: str = "rosette"
    fov_h_deg: float = 70.4
    fov_v_deg: float = 77.2
    f1_hz: float = 113.3
    f2_hz: float = -77.9
    noise_return_frac: float = 0.004

    def directions(self, k):
        """Nominal unit directions (n_cols, n_rings, 3) of sweep k, and the tangent basis (azimuth, elevation)
        for the bearing noise: the pattern runs on in time from sweep 0, so no two sweeps share their directions."""
        t = int(k) / self.rate_hz + self.column_offsets()
        lines = np.arange(self.n_rings)
        if self.pattern == "rosette":
            ph = 2.0 * np.pi * lines / self.n_rings  # each line's prism phase
            w1 = 2.0 * np.pi * self.f1_hz * t[:, None] + ph[None, :]
            w2 = 2.0 * np.pi * self.f2_hz * t[:, None] - ph[None, :]
            az = np.deg2rad(0.5 * self.fov_h_deg) * 0.5 * (np.cos(w1) + np.cos(w2))
            el = np.deg2rad(0.5 * self.fov_v_deg) * 0.5 * (np.sin(w1) + np.sin(w2))
        elif self.pattern == "spin":
            az = 2.0 * np.pi * (self.f1_hz * t[:, None] + lines[None, :] / self.n_rings)
            mid = np.deg2rad(0.5 * (self.elev_min_deg + self.elev_max_deg))
            half = np.deg2rad(0.5 * (self.elev_max_deg - self.elev_min_deg))
            el = mid + half * np.sin(2.0 * np.pi * (self.f2_hz * t[:, None] + lines[None, :] / self.n_rings))
        else:
            raise ValueError(f"unknown Livox pattern {self.pattern!r}; use rosette or spin")
        ca, sa, ce, se = np.cos(az), np.sin(az), np.cos(el), np.sin(el)
        d = np.stack([ce * ca, ce * sa, se], -1)
        e_az = np.stack([-sa, ca, np.zeros_like(az)], -1)
        e_el = np.stack([-se * ca, -se * sa, ce], -1)
        return d, e_az, e_el

    def driver_output(self, sw, rng):
        """The cast sweep `sw` plus the driver's tags and the noise returns.

        A fraction `noise_return_frac` of the returns gets an extra return on the same ray at 5-60 % of its
        range (at least `min_range`), right after it in time, tagged as noise (spatial or intensity) with a
        low reflectivity and primitive -1; real returns are tagged TAG_RETURN_1. Counter `noise_returns`.
        """
        n = sw["points"].shape[0]
        k = rng.binomial(n, self.noise_return_frac) if n else 0
        src = np.sort(rng.choice(n, size=k, replace=False)) if k else np.zeros(0, np.int64)
        rng_src = np.linalg.norm(sw["points"][src], axis=1)
        frac = rng.uniform(0.05, 0.6, k)
        frac = np.maximum(frac, self.min_range / np.maximum(rng_src, 1e-9))
        noise_pts = sw["points"][src] * frac[:, None]
        noise_tag = np.where(rng.random(k) < 0.5, TAG_SPATIAL_NOISE, TAG_INTENSITY_NOISE) | TAG_RETURN_1
        at = src + 1  # insert after the source return: same firing instant, time order kept
        out = dict(sw)
        out["points"] = np.insert(sw["points"], at, noise_pts, axis=0)
        out["ring"] = np.insert(sw["ring"], at, sw["ring"][src])
        out["col"] = np.insert(sw["col"], at, sw["col"][src])
        out["intensity"] = np.round(np.insert(sw["intensity"], at, np.full(k, 2.0, np.float32))).astype(np.float32)
        out["prim"] = np.insert(sw["prim"], at, np.full(k, -1))
        out["tag"] = np.insert(np.full(n, TAG_RETURN_1, np.uint8), at, noise_tag.astype(np.uint8))
        out["counters"] = dict(sw["counters"], noise_returns=int(k))
        return out


# Avia: 70.4 x 77.2 deg rosette, 6 lines, 240 000 points/s at 10 Hz
register(LivoxModel("avia", 6, -38.6, 38.6, 4000, min_range=1.0, layout="livox", lidar_type=1, timestamp_unit=3,
                    topic="/livox/lidar", pattern="rosette", fov_h_deg=70.4, fov_v_deg=77.2, f1_hz=113.3,
                    f2_hz=-77.9))
# Mid-360: 360 x 59 deg (-7..52), 4 lines, 200 000 points/s at 10 Hz, IMU in g
register(LivoxModel("mid360", 4, -7.0, 52.0, 5000, min_range=0.1, layout="livox", lidar_type=1, timestamp_unit=3,
                    topic="/livox/lidar", pattern="spin", fov_h_deg=360.0, fov_v_deg=59.0, f1_hz=27.1,
                    f2_hz=1013.7, imu_in_g=True))


# ---------------------------------------------------------------------------------------------
# the driver's messages
# ---------------------------------------------------------------------------------------------
def custom_msgtype(storage: str) -> str:
    """The CustomMsg type a Livox bag of this storage carries (ROS 1: livox_ros_driver, ROS 2: driver2)."""
    from ..io.livox import CUSTOM_MSG_TYPES  # (livox_ros_driver2, livox_ros_driver)

    return CUSTOM_MSG_TYPES[1] if storage == "ros1" else CUSTOM_MSG_TYPES[0]


def livox_cdr(scan, fmt: str, frame_id: str) -> bytes:
    """ROS 2 CDR bytes of one simulated Livox sweep as the driver publishes it.

    fmt "pointcloud2": livox_ros_driver2 with xfer_format 0 (x y z intensity tag line timestamp, absolute ns);
    fmt "custom": CustomMsg (timebase ns, per-point offset_time ns, reflectivity, tag, line). Both carry the
    same integer nanosecond point times and integer reflectivities, so the two bags decode to the same scan.
    """
    from ..io.bags import POINTCLOUD2, pointcloud_message, typestore
    from ..io.livox import encode_custom_cdr
    from ..io.pointcloud import _stamp_to_sec_nsec, cloud_array

    sec, nsec = _stamp_to_sec_nsec(scan.stamp)
    timebase = sec * 1_000_000_000 + nsec
    off_ns = np.round(np.asarray(scan.time, dtype=np.float64) * 1e9).astype(np.int64)
    tag = scan.tag
    if fmt == "custom":
        return encode_custom_cdr(timebase, off_ns, scan.points, scan.intensity, tag, scan.ring, frame_id)
    if fmt != "pointcloud2":
        raise ValueError(f"unknown Livox format {fmt!r}; use {' or '.join(LIVOX_FORMATS)}")
    arr = cloud_array(scan.points, intensity=np.round(scan.intensity), ring=scan.ring, layout="livox",
                      stamp=(sec, nsec))
    arr["timestamp"] = (timebase + off_ns).astype(np.float64)
    arr["tag"] = tag
    return bytes(typestore().serialize_cdr(pointcloud_message(arr, (sec, nsec), frame_id=frame_id), POINTCLOUD2))
