"""Small numpy geometry helpers shared by the stages (stateless, float64).

Rotations are (..., 3, 3) matrices; axis-angle vectors are (..., 3) with angle = norm in
radians. Poses are cam_from_world (see ``types``).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "angle_between_deg",
    "distort",
    "pixels_to_rays",
    "project",
    "project_to_so3",
    "relative_pose",
    "rotation_angle_deg",
    "skew",
    "so3_exp",
    "so3_log",
    "triangulate_dlt",
    "umeyama",
    "undistort",
]


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) axis-angle -> (..., 3, 3) rotation."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 3) axis-angle, stable near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.sin(theta)
    out = np.empty(R.shape[:-2] + (3,))
    near_pi = theta > np.pi - 1e-3
    regular = ~near_pi
    th, s = theta[regular], sin[regular]
    factor = np.where(th < 1e-8, 0.5 + th**2 / 12.0, th / (2.0 * np.where(th < 1e-8, 1.0, s)))
    out[regular] = v[regular] * factor[..., None]
    if np.any(near_pi):
        Rp = R[near_pi]
        # R = 2 a a^T - I at theta = pi: the axis is the largest column of (R + I).
        M = (Rp + np.eye(3)) / 2.0
        diag = np.diagonal(M, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        axis = M[np.arange(len(k)), :, k] / np.sqrt(np.maximum(diag[np.arange(len(k)), k], 1e-12))[..., None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        # fix the sign with the (small) antisymmetric part
        sgn = np.sign(np.sum(axis * v[near_pi], -1))
        sgn[sgn == 0] = 1.0
        out[near_pi] = axis * (sgn * theta[near_pi])[..., None]
    return out


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to each (..., 3, 3) matrix."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of each (..., 3, 3) rotation in degrees."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between (..., 3) vectors (0 where one has zero length)."""
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    cos = np.sum(a * b, -1) / np.maximum(na * nb, 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def relative_pose(R_i: np.ndarray, t_i: np.ndarray, R_j: np.ndarray, t_j: np.ndarray):
    """cam_j_from_cam_i from two cam_from_world poses: returns (R_ji, t_ji)."""
    R_ji = R_j @ np.swapaxes(R_i, -1, -2)
    t_ji = t_j - np.einsum("...ij,...j->...i", R_ji, t_i)
    return R_ji, t_ji


def distort(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """OpenCV radial-tangential distortion of normalised coords (..., 2); dist = [k1,k2,p1,p2]."""
    k1, k2, p1, p2 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], -1)


def undistort(xy_d: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert ``distort`` by fixed-point iteration (exact for zero distortion)."""
    xy = np.array(xy_d, dtype=np.float64)
    if not np.any(dist):
        return xy
    for _ in range(iterations):
        xy = xy - (distort(xy, dist) - xy_d)
    return xy


def pixels_to_rays(uv: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(..., 2) pixels (+0.5 convention) -> (..., 3) unit rays in camera coordinates.

    params: (8,) OpenCV layout ``[fx, fy, cx, cy, k1, k2, p1, p2]``.
    """
    fx, fy, cx, cy = params[:4]
    xy_d = np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy], -1)
    xy = undistort(xy_d, np.asarray(params[4:8]))
    rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def project(X_cam: np.ndarray, params: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixels (+0.5 convention), OpenCV model."""
    z = X_cam[..., 2:3]
    xy = X_cam[..., :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)
    xy = distort(xy, np.asarray(params[4:8]))
    return np.stack([params[0] * xy[..., 0] + params[2], params[1] * xy[..., 1] + params[3]], -1)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """Similarity (s, R, t) minimising ||dst - (s R src + t)||^2 for (N, 3) point sets."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / src.shape[0]
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var = np.mean(np.sum(xs**2, 1))
    s = float(np.trace(np.diag(S) @ D) / var) if (with_scale and var > 0) else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def triangulate_dlt(rays_world: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Least-squares intersection of rays: (M, 3) unit directions and (M, 3) origins -> (3,)."""
    A = np.eye(3)[None] - rays_world[:, :, None] * rays_world[:, None, :]
    return np.linalg.solve(A.sum(0) + 1e-12 * np.eye(3), np.einsum("mij,mj->i", A, centers))
