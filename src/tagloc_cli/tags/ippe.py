"""IPPE for a square tag, vectorized over many tags: the two poses OpenCV's SOLVEPNP_IPPE_SQUARE gives.

PERF: :func:`tagloc_cli.tags.pose.estimate_tag_pose` calls ``cv2.solvePnPGeneric`` once per tag
(0.2-0.6 ms with its Python around it). The covariance model of a pose-only recorded detection
(``tags.recorded``) runs IPPE on corners projected from the recorded pose, for every detection of
a log: here all at once. The method is Collins and Bartoli's (Infinitesimal Plane-based Pose
Estimation, 2014) as OpenCV implements it for a square: the homography from the square's four
corners in closed form, its Jacobian at the tag centre, the two rotations that Jacobian allows,
each one's least-squares translation. Tests compare both solutions with OpenCV's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def _homography_square(p: F64, h: F64) -> F64:
    """H (B, 3, 3) taking the square of half side ``h`` (B,) (official corner order) to the
    normalized points ``p`` (B, 4, 2), H[2, 2] = 1, in closed form."""
    p1x, p1y = -p[:, 0, 0], -p[:, 0, 1]
    p2x, p2y = -p[:, 1, 0], -p[:, 1, 1]
    p3x, p3y = -p[:, 2, 0], -p[:, 2, 1]
    p4x, p4y = -p[:, 3, 0], -p[:, 3, 1]
    inv = -1.0 / (h * (p1x * p2y - p2x * p1y - p1x * p4y + p2x * p3y - p3x * p2y + p4x * p1y
                       + p3x * p4y - p4x * p3y))
    H = np.empty((len(p), 3, 3))
    H[:, 0, 0] = inv * (p1x * p3x * p2y - p2x * p3x * p1y - p1x * p4x * p2y + p2x * p4x * p1y
                        - p1x * p3x * p4y + p1x * p4x * p3y + p2x * p3x * p4y - p2x * p4x * p3y)
    H[:, 0, 1] = inv * (p1x * p2x * p3y - p1x * p3x * p2y - p1x * p2x * p4y + p2x * p4x * p1y
                        + p1x * p3x * p4y - p3x * p4x * p1y - p2x * p4x * p3y + p3x * p4x * p2y)
    H[:, 0, 2] = inv * h * (p1x * p2x * p3y - p2x * p3x * p1y - p1x * p2x * p4y + p1x * p4x * p2y
                            - p1x * p4x * p3y + p3x * p4x * p1y + p2x * p3x * p4y - p3x * p4x * p2y)
    H[:, 1, 0] = inv * (p1x * p2y * p3y - p2x * p1y * p3y - p1x * p2y * p4y + p2x * p1y * p4y
                        - p3x * p1y * p4y + p4x * p1y * p3y + p3x * p2y * p4y - p4x * p2y * p3y)
    H[:, 1, 1] = inv * (p2x * p1y * p3y - p3x * p1y * p2y - p1x * p2y * p4y + p4x * p1y * p2y
                        + p1x * p3y * p4y - p4x * p1y * p3y - p2x * p3y * p4y + p3x * p2y * p4y)
    H[:, 1, 2] = inv * h * (p1x * p2y * p3y - p3x * p1y * p2y - p2x * p1y * p4y + p4x * p1y * p2y
                            - p1x * p3y * p4y + p3x * p1y * p4y + p2x * p3y * p4y - p4x * p2y * p3y)
    H[:, 2, 0] = -inv * (p1x * p3y - p3x * p1y - p1x * p4y - p2x * p3y + p3x * p2y + p4x * p1y
                         + p2x * p4y - p4x * p2y)
    H[:, 2, 1] = inv * (p1x * p2y - p2x * p1y - p1x * p3y + p3x * p1y + p2x * p4y - p4x * p2y
                        - p3x * p4y + p4x * p3y)
    H[:, 2, 2] = 1.0
    return H


def _rotations(j: F64, v: F64) -> tuple[F64, F64]:
    """The two rotations (B, 3, 3) a plane's homography Jacobian ``j`` (B, 2, 2) at a point seen
    along the normalized ray ``v`` (B, 2) allows (IPPE's Algorithm 1)."""
    p, q = v[:, 0], v[:, 1]
    s = np.sqrt(p * p + q * q + 1.0)
    t = np.sqrt(p * p + q * q)
    costh = 1.0 / s
    sinth = np.sqrt(1.0 - 1.0 / (s * s))
    with np.errstate(divide="ignore", invalid="ignore"):
        k0 = np.where(t > 0, p / t, 0.0)
        k1 = np.where(t > 0, q / t, 0.0)
    # Rv: the rotation taking (p, q, 1) onto the optical axis
    Rv = np.empty((len(p), 3, 3))
    Rv[:, 0, 0] = (costh - 1.0) * k0 * k0 + 1.0
    Rv[:, 0, 1] = k0 * k1 * (costh - 1.0)
    Rv[:, 0, 2] = k0 * sinth
    Rv[:, 1, 0] = k0 * k1 * (costh - 1.0)
    Rv[:, 1, 1] = (costh - 1.0) * k1 * k1 + 1.0
    Rv[:, 1, 2] = k1 * sinth
    Rv[:, 2, 0] = -k0 * sinth
    Rv[:, 2, 1] = -k1 * sinth
    Rv[:, 2, 2] = (costh - 1.0) * (k0 * k0 + k1 * k1) + 1.0
    b00 = Rv[:, 0, 0] - p * Rv[:, 2, 0]
    b01 = Rv[:, 0, 1] - p * Rv[:, 2, 1]
    b10 = Rv[:, 1, 0] - q * Rv[:, 2, 0]
    b11 = Rv[:, 1, 1] - q * Rv[:, 2, 1]
    dt = 1.0 / (b00 * b11 - b01 * b10)
    i00, i01, i10, i11 = dt * b11, -dt * b01, -dt * b10, dt * b00
    a00 = i00 * j[:, 0, 0] + i01 * j[:, 1, 0]
    a01 = i00 * j[:, 0, 1] + i01 * j[:, 1, 1]
    a10 = i10 * j[:, 0, 0] + i11 * j[:, 1, 0]
    a11 = i10 * j[:, 0, 1] + i11 * j[:, 1, 1]
    # the largest singular value of A, then the 2x2 block of the rotation it scales
    s00 = a00 * a00 + a01 * a01
    s01 = a00 * a10 + a01 * a11
    s11 = a10 * a10 + a11 * a11
    gamma = np.sqrt(0.5 * (s00 + s11 + np.sqrt((s00 - s11) * (s00 - s11) + 4.0 * s01 * s01)))
    r00, r01, r10, r11 = a00 / gamma, a01 / gamma, a10 / gamma, a11 / gamma
    c0 = np.sqrt(np.maximum(1.0 - r00 * r00 - r10 * r10, 0.0))
    c1 = np.sqrt(np.maximum(1.0 - r01 * r01 - r11 * r11, 0.0))
    c1 = np.where(-r00 * r01 - r10 * r11 < 0, -c1, c1)
    out = []
    for sign in (1.0, -1.0):
        b0, b1 = sign * c0, sign * c1
        # columns of the rotation in Rv's frame: (r00, r10, b0), (r01, r11, b1), their cross product
        M = np.empty((len(p), 3, 3))
        M[:, 0, 0], M[:, 1, 0], M[:, 2, 0] = r00, r10, b0
        M[:, 0, 1], M[:, 1, 1], M[:, 2, 1] = r01, r11, b1
        M[:, 0, 2] = r10 * b1 - b0 * r11
        M[:, 1, 2] = b0 * r01 - r00 * b1
        M[:, 2, 2] = r00 * r11 - r01 * r10
        out.append(Rv @ M)
    return out[0], out[1]


def _translation(obj: F64, p: F64, R: F64) -> F64:
    """The least-squares translation (B, 3) of rotation R for object points ``obj`` (B, 4, 3)
    seen at normalized points ``p`` (B, 4, 2) (IPPE's linear system, algebraic error)."""
    r = np.einsum("bij,bkj->bki", R, obj)  # (B, 4, 3)
    a2, b2 = -p[..., 0], -p[..., 1]
    n = float(obj.shape[1])
    A02 = a2.sum(axis=1)
    A12 = b2.sum(axis=1)
    A22 = (a2 * a2 + b2 * b2).sum(axis=1)
    bx = p[..., 0] * r[..., 2] - r[..., 0]
    by = p[..., 1] * r[..., 2] - r[..., 1]
    b0, b1, b2s = bx.sum(axis=1), by.sum(axis=1), (a2 * bx + b2 * by).sum(axis=1)
    det_inv = 1.0 / (n * n * A22 - n * A12 * A12 - A02 * n * A02)
    S00, S01, S02 = n * A22 - A12 * A12, A02 * A12, -A02 * n
    S10, S11, S12 = A12 * A02, n * A22 - A02 * A02, -n * A12
    S20, S21, S22 = -n * A02, -n * A12, n * n
    return np.stack([det_inv * (S00 * b0 + S01 * b1 + S02 * b2s),
                     det_inv * (S10 * b0 + S11 * b1 + S12 * b2s),
                     det_inv * (S20 * b0 + S21 * b1 + S22 * b2s)], axis=1)


def ippe_square(und_px: F64, K: F64, size_m: F64) -> tuple[F64, F64, F64, F64]:
    """Both IPPE poses of square tags: ideal pixels (B, 4, 2) in the official corner order, the
    camera matrix (3, 3, no skew), the tags' sides (B,) -> (R1, t1, R2, t2), unordered."""
    from tagloc_cli.tags.pose import tag_object_points

    pn = np.empty_like(und_px)
    pn[..., 0] = (und_px[..., 0] - K[0, 2]) / K[0, 0]
    pn[..., 1] = (und_px[..., 1] - K[1, 2]) / K[1, 1]
    h = 0.5 * np.asarray(size_m, dtype=np.float64)
    H = _homography_square(pn, h)
    j = np.empty((len(pn), 2, 2))
    j[:, 0, 0] = H[:, 0, 0] - H[:, 2, 0] * H[:, 0, 2]
    j[:, 0, 1] = H[:, 0, 1] - H[:, 2, 1] * H[:, 0, 2]
    j[:, 1, 0] = H[:, 1, 0] - H[:, 2, 0] * H[:, 1, 2]
    j[:, 1, 1] = H[:, 1, 1] - H[:, 2, 1] * H[:, 1, 2]
    Ra, Rb = _rotations(j, H[:, :2, 2])
    obj = np.stack([tag_object_points(float(s)) for s in np.broadcast_to(size_m, (len(pn),))])
    return Ra, _translation(obj, pn, Ra), Rb, _translation(obj, pn, Rb)
