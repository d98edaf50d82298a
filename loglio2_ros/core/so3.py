"""SO(3) tools used everywhere: skew, Exp/Log, right Jacobians, quaternions.

Rotations are 3x3 float64 matrices; quaternions are (x, y, z, w) as in ROS and TUM files.
Every function is a numba kernel (usable from other kernels); the `*_batch` forms are vectorised numpy.
"""
import numpy as np
from numba import njit

_EPS = 1e-10


@njit(cache=True, nogil=True)
def skew(v):
    """[v]x such that skew(a) @ b = a x b."""
    m = np.zeros((3, 3))
    m[0, 1] = -v[2]
    m[0, 2] = v[1]
    m[1, 0] = v[2]
    m[1, 2] = -v[0]
    m[2, 0] = -v[1]
    m[2, 1] = v[0]
    return m


@njit(cache=True, nogil=True)
def exp(w):
    """Exp map R = Exp(w) (Rodrigues)."""
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    k = skew(w)
    if theta < _EPS:
        return np.eye(3) + k + 0.5 * (k @ k)
    a = np.sin(theta) / theta
    b = (1.0 - np.cos(theta)) / (theta * theta)
    return np.eye(3) + a * k + b * (k @ k)


@njit(cache=True, nogil=True)
def log(R):
    """Log map w = Log(R), |w| <= pi."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    theta = np.arccos(c)
    v = np.empty(3)
    v[0] = R[2, 1] - R[1, 2]
    v[1] = R[0, 2] - R[2, 0]
    v[2] = R[1, 0] - R[0, 1]
    if theta < 1e-7:
        return 0.5 * v
    if np.pi - theta < 1e-5:
        # near pi: axis from the symmetric part
        B = 0.5 * (R + R.T) - c * np.eye(3)
        i = 0
        if B[1, 1] > B[i, i]:
            i = 1
        if B[2, 2] > B[i, i]:
            i = 2
        axis = B[:, i] / np.sqrt(max(B[i, i], 1e-300))
        if axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2] < 0:
            axis = -axis
        return theta * axis
    return (theta / (2.0 * np.sin(theta))) * v


@njit(cache=True, nogil=True)
def right_jacobian(w):
    """J_r(w): Exp(w + dw) ~= Exp(w) Exp(J_r(w) dw)."""
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    k = skew(w)
    if theta < 1e-6:
        return np.eye(3) - 0.5 * k + (k @ k) / 6.0
    t2 = theta * theta
    return np.eye(3) - (1.0 - np.cos(theta)) / t2 * k + (theta - np.sin(theta)) / (t2 * theta) * (k @ k)


@njit(cache=True, nogil=True)
def right_jacobian_inv(w):
    """J_r(w)^-1."""
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    k = skew(w)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * k + (k @ k) / 12.0
    t2 = theta * theta
    return np.eye(3) + 0.5 * k + (1.0 / t2 - (1.0 + np.cos(theta)) / (2.0 * theta * np.sin(theta))) * (k @ k)


@njit(cache=True, nogil=True)
def quat_from_matrix(R):
    """(x, y, z, w) with w >= 0."""
    q = np.empty(4)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = np.sqrt(tr + 1.0) * 2.0
        q[3] = 0.25 * s
        q[0] = (R[2, 1] - R[1, 2]) / s
        q[1] = (R[0, 2] - R[2, 0]) / s
        q[2] = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        q[3] = (R[2, 1] - R[1, 2]) / s
        q[0] = 0.25 * s
        q[1] = (R[0, 1] + R[1, 0]) / s
        q[2] = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        q[3] = (R[0, 2] - R[2, 0]) / s
        q[0] = (R[0, 1] + R[1, 0]) / s
        q[1] = 0.25 * s
        q[2] = (R[1, 2] + R[2, 1]) / s
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        q[3] = (R[1, 0] - R[0, 1]) / s
        q[0] = (R[0, 2] + R[2, 0]) / s
        q[1] = (R[1, 2] + R[2, 1]) / s
        q[2] = 0.25 * s
    if q[3] < 0:
        q = -q
    return q / np.sqrt(np.sum(q * q))


@njit(cache=True, nogil=True)
def matrix_from_quat(q):
    """Rotation matrix from (x, y, z, w); normalises q."""
    n = np.sqrt(np.sum(q * q))
    x, y, z, w = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * w)
    R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w)
    R[2, 1] = 2 * (y * z + x * w)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@njit(cache=True, nogil=True)
def exp_batch(W):
    """Exp of each row of W (N, 3) -> (N, 3, 3)."""
    out = np.empty((W.shape[0], 3, 3))
    for i in range(W.shape[0]):
        out[i] = exp(W[i])
    return out


def project_to_so3(R):
    """Nearest rotation (SVD), for cleaning accumulated round-off."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt
