"""Start-up at rest, an optional strategy of the estimator step beyond the paper (FAST-LIO2 and LOG-LIO2 only
average the first IMU samples): the static initialisation window and zero-velocity updates while the sensor has
not moved yet.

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

    def begin(self, p0: np.ndarray, t0: float, moving: bool) -> None:
        """The filter starts at position p0, time t0; moving: the IMU showed motion in the window (no rest)."""
        self.at_rest = not moving
        self._origin = (p0.copy(), t0)

    def update(self, state: ieskf.State, P: np.ndarray, imu: ImuSamples, p_prior: np.ndarray,
               t: float) -> Tuple[ieskf.State, np.ndarray, bool]:
        """After the LiDAR update of the scan ending at t (p_prior: the propagated position): a zero-velocity
        update with sigma zupt_sigma (m/s) while at rest. -> (state, P, applied).

        The rest ends for good when the IMU shows motion (`observe`), when the LiDAR corrects the position by more
        than zupt_motion (m) in one scan, has moved it zupt_max_displacement (m) from the start, or zupt_max_time
        (s) after the start (a smooth or constant-velocity start looks static to an IMU, not to the LiDAR; a
        constant-velocity start along a degenerate axis fools both)."""
        if not (self.at_rest and self.cfg.zero_velocity_updates):
            return state, P, False
        cfg = self.cfg
        p0, t0 = self._origin
        jump = float(np.linalg.norm(state.p - p_prior))
        why = None
        if len(imu) and self.observe(imu):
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
