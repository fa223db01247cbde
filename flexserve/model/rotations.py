"""Unit quaternions on blocks of rotations, in numpy: what the per-block pose path needs.

The robot pose is interpolated to every F/T sample time and averaged per estimation window as
quaternions, so the path from the RTDE pose to the window mean stays in one representation (and
the slerp and the sign continuity, which scipy's Rotation does not offer on arrays of pairs, are
here). scipy stays the reference in the tests. Quaternions are
``(n, 4)`` arrays in scipy's scalar-last order ``(x, y, z, w)``; rotation vectors ``(n, 3)`` are
axis times angle [rad], as UR's TCP pose and scipy's ``as_rotvec`` (angle in [0, pi]).
"""

from __future__ import annotations

import numpy as np

_SMALL = 1e-8  # below this angle [rad] the series forms are exact to double precision


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """exp: rotation vectors (n, 3) -> unit quaternions (n, 4)."""
    r = np.asarray(rotvec, dtype=np.float64)
    angle = np.sqrt(np.vecdot(r, r))
    half = 0.5 * angle
    small = angle < _SMALL
    # sin(angle/2)/angle, with its series 1/2 - angle^2/48 near 0
    scale = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    out = np.empty((r.shape[0], 4))
    np.multiply(r, scale[:, None], out=out[:, :3])
    np.cos(half, out=out[:, 3])
    return out


def rotvec_from_quat(quat: np.ndarray) -> np.ndarray:
    """log: unit quaternions (n, 4) -> rotation vectors (n, 3) with angle in [0, pi]."""
    q = np.asarray(quat, dtype=np.float64)
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)  # q and -q are one rotation: take w >= 0
    xyz, w = q[:, :3], q[:, 3]
    norm = np.sqrt(np.vecdot(xyz, xyz))
    angle = 2.0 * np.arctan2(norm, w)
    small = norm < _SMALL
    scale = np.where(small, 2.0 / np.where(w == 0, 1.0, w), angle / np.where(small, 1.0, norm))
    return xyz * scale[:, None]


def _quadratic_form_of_matrix() -> np.ndarray:
    """T (16, 9) with vec(R(q)) = vec(q q^T) T for R of the quaternion q = (x, y, z, w) scaled by |q|^2."""
    t = np.zeros((4, 4, 3, 3))
    x, y, z, w = range(4)

    def add(i: int, j: int, terms: tuple[tuple[float, int, int], ...]) -> None:
        for sign, a, b in terms:
            t[a, b, i, j] += sign

    add(0, 0, ((1, w, w), (1, x, x), (-1, y, y), (-1, z, z)))
    add(1, 1, ((1, w, w), (-1, x, x), (1, y, y), (-1, z, z)))
    add(2, 2, ((1, w, w), (-1, x, x), (-1, y, y), (1, z, z)))
    add(0, 1, ((1, x, y), (1, y, x), (-1, z, w), (-1, w, z)))
    add(1, 0, ((1, x, y), (1, y, x), (1, z, w), (1, w, z)))
    add(0, 2, ((1, x, z), (1, z, x), (1, y, w), (1, w, y)))
    add(2, 0, ((1, x, z), (1, z, x), (-1, y, w), (-1, w, y)))
    add(1, 2, ((1, y, z), (1, z, y), (-1, x, w), (-1, w, x)))
    add(2, 1, ((1, y, z), (1, z, y), (1, x, w), (1, w, x)))
    t = t.reshape(16, 9)
    t.flags.writeable = False
    return t


_MATRIX_OF_QUADRATIC = _quadratic_form_of_matrix()


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of quaternions (n, 4), normalised as scipy's ``from_quat`` does.

    Every entry of R(q) is a quadratic form in q divided by |q|^2 (the usual formula with the unit
    norm written as x^2 + y^2 + z^2 + w^2), so the chordal mean of a few quaternions, left
    unnormalised, gives the rotation scipy would give it, in one matrix product.
    """
    q = np.asarray(quat, dtype=np.float64)
    n = q.shape[0]
    squares = (q[:, :, None] * q[:, None, :]).reshape(n, 16)
    return ((squares @ _MATRIX_OF_QUADRATIC) / np.vecdot(q, q)[:, None]).reshape(n, 3, 3)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (rotation b first, then a), row by row (or broadcast).

    With one ``b`` (4,) for all rows of ``a`` (n, 4) the product is linear in a: one matrix product.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if b.ndim == 1 and a.ndim == 2:
        bx, by, bz, bw = b.tolist()
        # row i is e_i ⊗ b (e_x, e_y, e_z, e_w): a ⊗ b is bilinear, so it is sum_i a_i (e_i ⊗ b)
        return a @ np.array([[bw, -bz, by, -bx], [bz, bw, -bx, -by], [-by, bx, bw, -bz], [bx, by, bz, bw]])
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))  # filled column by column: no stack, no moveaxis
    out[..., 0] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 1] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 2] = aw * bz + ax * by - ay * bx + az * bw
    out[..., 3] = aw * bw - ax * bx - ay * by - az * bz
    return out


def continuous_quaternions(quat: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Flip signs so consecutive quaternions (n, 4) lie in one hemisphere (q and -q are one rotation),
    continuing from ``previous`` (4,) (the last one before these, if any).

    Then each consecutive pair is at most 90 degrees apart on the unit sphere of quaternions (the
    short arc for :func:`quat_slerp`), and means over a few of them, normalised, are the chordal
    mean rotation.
    """
    q = np.asarray(quat, dtype=np.float64)
    reference = np.concatenate([q[:1] if previous is None else np.asarray(previous, np.float64)[None], q[:-1]])
    flips = np.cumprod(np.where(np.vecdot(q, reference) < 0, -1.0, 1.0))
    return q * flips[:, None]


def quat_slerp(start: np.ndarray, end: np.ndarray, fraction: np.ndarray) -> np.ndarray:
    """Row by row, ``fraction`` (n,) of the way from ``start`` to ``end`` (n, 4) along the great arc.

    The pairs must lie in one hemisphere (start . end >= 0, :func:`continuous_quaternions`), so the
    arc is the short one. Written with the angle from atan2 of the part of ``end`` orthogonal to
    ``start``, which stays accurate for the nearly equal rotations of consecutive robot states.
    """
    dot = np.vecdot(start, end)
    orthogonal = end - dot[:, None] * start  # |orthogonal| = sin(angle), start . orthogonal = 0
    sine = np.sqrt(np.vecdot(orthogonal, orthogonal))
    angle = np.arctan2(sine, dot) * fraction
    tiny = sine < _SMALL * _SMALL  # equal rotations: sin(f angle) / sin(angle) -> f
    along = np.where(tiny, fraction, np.sin(angle) / np.where(tiny, 1.0, sine))
    return np.cos(angle)[:, None] * start + along[:, None] * orthogonal
