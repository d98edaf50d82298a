"""Start-up, an optional strategy of the estimator step beyond the paper (FAST-LIO2 and LOG-LIO2 only average the
first IMU samples): the static initialisation window, zero-velocity updates while IMU and LiDAR agree that the
sensor has not moved yet, and the test for a moving start (`moving_start`).

The initialiser (`imu.ImuInitializer`) assumes rest; a v = 0 pseudo-measurement per scan (`ieskf.
zero_velocity_update`) turns the integration error of its short gravity estimate into a correction of g and b_a,
which nothing else corrects along an axis without LiDAR information (a tunnel's).
"""
from __future__ import annotations

import logging
from typing import Optional, Tuple

import numpy as np

from loglio2_ros.core import ieskf
from loglio2_ros.core.config import StartupConfig
from loglio2_ros.core.imu import _rotation_between
from loglio2_ros.core.measurements import ImuSamples

log = logging.getLogger("loglio2_ros.odometry")


class StartupRest:
    """The rest of one run: the IMU means since the start, whether the sensor is still at rest, where it began."""

    def __init__(self, cfg: StartupConfig):
        self.cfg = cfg
        self._t0 = self._t1 = 0.0
        self._gyro_sum = np.zeros(3)
        self._acc_sum = np.zeros(3)
        self._n = 0
        self.at_rest = True
        self._origin: Optional[Tuple[np.ndarray, float]] = None

    def span(self) -> float:
        """Seconds of IMU averaged so far."""
        return (self._t1 - self._t0) if self._n >= 2 else 0.0

    def observe(self, imu: ImuSamples) -> bool:
        """Add a batch to the running means; -> does its mean differ from the means so far by more than
        imu_motion_gyro (rad/s) or, relative to |mean acc|, imu_motion_acc (motion seen by the IMU)?"""
        if len(imu) == 0:
            return False
        if self._n == 0:
            self._t0 = float(imu.t[0])
        self._t1 = float(imu.t[-1])
        moving = False
        if self._n:
            mg = self._gyro_sum / self._n
            ma = self._acc_sum / self._n
            dg = np.linalg.norm(imu.gyro.mean(axis=0) - mg)  # batch means: robust to white noise
            da = np.linalg.norm(imu.acc.mean(axis=0) - ma) / max(np.linalg.norm(ma), 1e-9)
            moving = bool(dg > self.cfg.imu_motion_gyro or da > self.cfg.imu_motion_acc)
        self._gyro_sum += imu.gyro.sum(axis=0)
        self._acc_sum += imu.acc.sum(axis=0)
        self._n += len(imu)
        return moving

    def moving_start(self, lidar_speed: float, imu_static: bool) -> bool:
        """At the first LiDAR update after initialisation: is the sensor moving (LiDAR-updated speed above
        moving_start_speed (m/s), or an IMU window that was not static)? Then there is no rest."""
        moving = lidar_speed > self.cfg.moving_start_speed or not imu_static
        if moving:
            self.at_rest = False
        return moving

    def moving_gravity(self, state: ieskf.State, P: np.ndarray, imu: ImuSamples,
                       acc_scale: float) -> Tuple[ieskf.State, np.ndarray]:
        """The attitude at a moving start, from gravity seen by the IMU corrected by the LiDAR velocity.

        The accelerometer reads f = a - g_b (body frame); moving with body velocity v_b = R^T v at body rate w,
        a = w x v_b (the along-track acceleration is left to the filter), so g_b = w x v_b - mean f. The world
        stays gravity-aligned: R (and v) are turned by the smallest rotation taking R (-g_b) onto +z; the gravity
        covariance opens to moving_gravity_sigma^2 (m/s^2)^2 across g (its tilt; no cross terms) for the
        along-track rest, |g| keeps the initial 1e-5."""
        if len(imu) == 0:
            return state, P
        w = imu.gyro.mean(axis=0) - state.bg
        f = imu.acc.mean(axis=0) * acc_scale - state.ba
        g_b = np.cross(w, state.R.T @ state.v) - f
        if not np.isfinite(g_b).all() or np.linalg.norm(g_b) < 1e-6:
            return state, P
        Rc = _rotation_between(state.R @ -g_b, np.array([0.0, 0.0, 1.0]))
        state = state.copy()
        state.R, state.v = Rc @ state.R, Rc @ state.v
        P = P.copy()
        P[15:18, :] = 0.0
        P[:, 15:18] = 0.0
        u = state.g / np.linalg.norm(state.g)  # tilt only: |g| keeps its initial variance
        P[15:18, 15:18] = (np.eye(3) - np.outer(u, u)) * self.cfg.moving_gravity_sigma ** 2 + np.outer(u, u) * 1e-5
        return state, P

    def begin(self, p0: np.ndarray, t0: float, moving: bool) -> None:
        """The filter starts at position p0, time t0; moving: the IMU showed motion in the window (no rest)."""
        self.at_rest = not moving
        self._origin = (p0.copy(), t0)

    def update(self, state: ieskf.State, P: np.ndarray, imu: ImuSamples, p_prior: np.ndarray,
               t: float) -> Tuple[ieskf.State, np.ndarray, bool]:
        """After the LiDAR update of the scan ending at t (p_prior: the propagated position): a zero-velocity
        update with sigma zupt_sigma (m/s) while at rest. -> (state, P, applied).

        Rest needs the LiDAR's agreement: it ends for good when the LiDAR-updated displacement from the start over
        the time since, at least rest_window (s), is faster than rest_max_speed (m/s), when the IMU shows motion (`observe`), when the LiDAR corrects the position by more
        than zupt_motion (m) in one scan, has moved it zupt_max_displacement (m) from the start, or zupt_max_time
        (s) after the start (a smooth or constant-velocity start looks static to an IMU, not to the LiDAR; a
        constant-velocity start along a degenerate axis fools both)."""
        if not (self.at_rest and self.cfg.zero_velocity_updates):
            return state, P, False
        cfg = self.cfg
        p0, t0 = self._origin
        jump = float(np.linalg.norm(state.p - p_prior))
        why = None
        lidar_speed = float(np.linalg.norm(state.p - p0)) / max(t - t0, cfg.rest_window)
        if lidar_speed > cfg.rest_max_speed:
            why = "the LiDAR shows motion (%.2f m/s since the start)" % lidar_speed
        elif len(imu) and self.observe(imu):
            why = "the IMU shows motion after %.2f s at rest" % self.span()
        elif jump > cfg.zupt_motion:
            why = "LiDAR correction of %.2f m in one scan" % jump
        elif np.linalg.norm(state.p - p0) > cfg.zupt_max_displacement:
            why = "moved %.2f m since initialisation" % np.linalg.norm(state.p - p0)
        elif t - t0 > cfg.zupt_max_time:
            why = "%.0f s since initialisation" % cfg.zupt_max_time
        if why is not None:
            self.at_rest = False
            log.info("%s: zero-velocity updates end", why)
            return state, P, False
        if len(imu) == 0:
            return state, P, False
        state, P = ieskf.zero_velocity_update(state, P, cfg.zupt_sigma)
        return state, P, True
