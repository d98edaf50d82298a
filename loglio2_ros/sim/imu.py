"""Simulated 6-axis MEMS IMU in the body frame (the input u = (a_m, omega_m) of the paper's §V filter).

    gyro = omega_b + b_g + n_g
    acc  = R^T (a_w - g_w) + b_a + n_a,   g_w = (0, 0, -9.81)   (specific force)

with white noise of continuous density sigma (per sqrt(Hz)) sampled as sigma * sqrt(rate) and
random-walk biases b_{k+1} = b_k + sigma_b sqrt(dt) xi. The filter's Q blocks (FAST-LIO2
convention, P += dt^2 F_w Q F_w^T) that match this model are Q = sigma^2 * rate for every block.
"""
import dataclasses
from dataclasses import dataclass

import numpy as np

from ..core.measurements import ImuSamples

GRAVITY = 9.81


@dataclass
class ImuNoise:
    """Continuous-time noise densities of a mid-range MEMS IMU."""

    gyro_density: float = 1.0e-3        # rad/s/sqrt(Hz)   (~0.06 deg/s/sqrt(Hz))
    acc_density: float = 1.0e-2         # m/s^2/sqrt(Hz)   (~1 mg/sqrt(Hz), vehicle vibration included)
    gyro_bias_rw: float = 2.0e-5        # rad/s^2/sqrt(Hz)
    acc_bias_rw: float = 3.0e-4         # m/s^3/sqrt(Hz)
    gyro_bias0: float = 3.0e-3          # rad/s, std of the initial bias per axis
    acc_bias0: float = 3.0e-2           # m/s^2, std of the initial bias per axis

    @staticmethod
    def none():
        return ImuNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @staticmethod
    def grade(name):
        """The noise of an IMU grade: "mems" (the defaults above) or "tactical" (a FOG / tactical-grade
        unit like the INS of a survey car: gyro ~0.2 deg/sqrt(h), ~0.5 deg/h in-run bias, accelerometer
        ~100 ug/sqrt(Hz) with vehicle vibration, ~0.5 mg initial bias)."""
        if name == "mems":
            return ImuNoise()
        if name == "tactical":
            return ImuNoise(gyro_density=5.0e-5, acc_density=1.0e-3, gyro_bias_rw=2.0e-7, acc_bias_rw=2.0e-5,
                            gyro_bias0=5.0e-5, acc_bias0=5.0e-3)
        raise ValueError(f"unknown imu_grade {name!r}; use mems or tactical")

    def scaled(self, f):
        """The same unit with every noise and bias standard deviation times f."""
        return ImuNoise(*(f * v for v in dataclasses.astuple(self)))

    def q_blocks(self, rate_hz):
        """noise_model.{gyr,acc,b_gyr,b_acc}_cov matching this model at `rate_hz` (variances)."""
        return {"gyr_cov": self.gyro_density ** 2 * rate_hz, "acc_cov": self.acc_density ** 2 * rate_hz,
                "b_gyr_cov": self.gyro_bias_rw ** 2 * rate_hz, "b_acc_cov": self.acc_bias_rw ** 2 * rate_hz}


def _random_walk(rng, n, sigma0, sigma_rw, dt):
    b0 = rng.standard_normal(3) * sigma0
    steps = rng.standard_normal((n, 3)) * (sigma_rw * np.sqrt(dt))
    steps[0] = 0.0
    return b0 + np.cumsum(steps, axis=0)


def simulate_imu(motion, noise: ImuNoise, rng, rate_hz, in_g=False):
    """IMU samples from a MotionState evaluated at the sample times.

    Returns (ImuSamples, gyro_bias (M,3), acc_bias (M,3)) -- biases in rad/s and m/s^2.
    """
    n = motion.t.size
    dt = 1.0 / rate_hz
    g_w = np.array([0.0, 0.0, -GRAVITY])
    f_w = motion.a - g_w
    acc = np.einsum("nji,nj->ni", motion.R, f_w)          # R^T (a_w - g_w)
    gyro = motion.omega.copy()
    bg = _random_walk(rng, n, noise.gyro_bias0, noise.gyro_bias_rw, dt)
    ba = _random_walk(rng, n, noise.acc_bias0, noise.acc_bias_rw, dt)
    gyro += bg + rng.standard_normal((n, 3)) * (noise.gyro_density * np.sqrt(rate_hz))
    acc += ba + rng.standard_normal((n, 3)) * (noise.acc_density * np.sqrt(rate_hz))
    if in_g:
        acc = acc / GRAVITY
    return ImuSamples(motion.t.copy(), gyro, acc), bg, ba
