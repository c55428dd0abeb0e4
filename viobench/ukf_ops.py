"""State operations for UKFs whose states hold angles or rotations: residuals, means, additions.

`RotationStateOps` bundles `add` / `residual` / `mean` for a state that stores rotations as rotation
vectors and/or wrap-around angles, with the covariance in the tangent space at the mean (right
perturbation R = R_mean Exp(delta)). `rotation_mean` is the weighted mean of rotations on the tangent
space; unlike `scipy.spatial.transform.Rotation.mean` it accepts the negative W0 weights of scaled
sigma points.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["wrap_angle", "angle_residual", "make_angle_residual", "make_angle_mean", "rotation_mean",
           "RotationStateOps"]



def wrap_angle(a):
    """Wrap angles (radians) into [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def angle_residual(a, b, indices: Sequence[int] | slice | None = None) -> np.ndarray:
    """``a - b`` with the entries at ``indices`` (all entries if None) wrapped into [-pi, pi)."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d = np.array(d, dtype=float, ndmin=1)
    if indices is None:
        return wrap_angle(d)
    d[indices] = wrap_angle(d[indices])
    return d


def make_angle_residual(indices: Sequence[int] | slice) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A ``residual(a, b)`` wrapping the given entries, for ``residual_x`` / ``residual_z``."""

    def residual(a, b):
        return angle_residual(a, b, indices)

    return residual


def make_angle_mean(indices: Sequence[int] | slice) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A ``mean(sigmas, weights)``: weighted mean, circular (atan2 of weighted sin/cos) at ``indices``.

    Works with negative weights; the circular entries are returned in [-pi, pi].
    """

    def mean(sigmas, weights):
        sigmas = np.asarray(sigmas, dtype=float)
        w = np.asarray(weights, dtype=float)
        m = w @ sigmas
        ang = sigmas[:, indices]
        m[indices] = np.arctan2(w @ np.sin(ang), w @ np.cos(ang))
        return m

    return mean


def rotation_mean(
    rotvecs,
    weights=None,
    *,
    method: str = "tangent",
    max_iter: int = 50,
    tol: float = 1e-13,
) -> np.ndarray:
    """Weighted mean of rotations given as rotation vectors (rows of an (N, 3) array).

    ``method="tangent"`` (default): iterate ``mu <- mu Exp(sum_i w_i Log(mu^-1 R_i))`` starting from
    the first rotation (the central sigma point), i.e. the weighted Karcher/geodesic mean. The
    weights are normalised to sum to one and may be negative (W0 of scaled sigma points), so
    it is an affine rather than convex combination on the tangent space; it is meant for clusters
    much smaller than pi. For a set placed symmetrically about a rotation (sigma points) it returns
    that rotation.

    ``method="chordal"``: the quaternion-eigenvector (chordal L2) mean that
    ``scipy.spatial.transform.Rotation.mean`` computes, but accepting negative weights. For
    non-negative weights it equals scipy's result; it differs from the tangent mean only at third
    order in the spread.

    Returns the mean as a rotation vector, shape (3,).
    """
    rv = np.asarray(rotvecs, dtype=float).reshape(-1, 3)
    n = rv.shape[0]
    w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (n,):
        raise ValueError(f"weights have shape {w.shape}, expected ({n},)")
    if not (np.all(np.isfinite(rv)) and np.all(np.isfinite(w))):
        raise ValueError("rotation_mean: non-finite rotation vectors or weights")
    total = float(np.sum(w))
    if abs(total) < 1e-300:
        raise ValueError("rotation_mean: weights sum to zero")
    w = w / total
    rots = Rotation.from_rotvec(rv)
    if method == "chordal":
        q = rots.as_quat()
        M = (q.T * w) @ q
        _, vecs = np.linalg.eigh(M)
        return Rotation.from_quat(vecs[:, -1]).as_rotvec()
    if method != "tangent":
        raise ValueError(f"unknown method {method!r}; use 'tangent' or 'chordal'")
    mu = rots[0]
    for _ in range(max_iter):
        d = (mu.inv() * rots).as_rotvec()
        # sum_i w_i d_i written about d_0 (weights sum to one), against the cancellation of
        # large alternating weights (cf. the Euclidean mean in the unscented transform).
        delta = d[0] + w[1:] @ (d[1:] - d[0])
        mu = mu * Rotation.from_rotvec(delta)
        if np.linalg.norm(delta) < tol:
            break
    return mu.as_rotvec()


def _as_slices(blocks) -> list[slice]:
    out = []
    for b in blocks:
        if isinstance(b, slice):
            out.append(b)
        else:
            start = int(b)
            out.append(slice(start, start + 3))
    return out


class RotationStateOps:
    """``add`` / ``residual`` / ``mean`` for vectors holding rotation vectors and wrap-around angles.

    Pattern for a state (or a measurement) with rotations, e.g. ``[p(3), v(3), phi(3)]`` where
    ``phi`` is the rotation vector of an attitude ``R = Exp(phi)``::

        ops = RotationStateOps(9, rotvec_blocks=[6])      # phi at entries 6:9
        ukf = UnscentedKalmanFilter(9, dim_z, fx, hx, SigmaPoints(9), x0, P0, Q, R,
                                    residual_x=ops.residual, mean_x=ops.mean, add_x=ops.add)

    The covariance of each rotation block lives in the tangent space at the current estimate with
    a right perturbation: ``add(x, d)`` sets ``R = R_x Exp(d)``; ``residual(a, b) = Log(R_b^-1 R_a)``;
    ``mean`` uses :func:`rotation_mean` (tangent method, negative weights allowed). Entries listed in
    ``angle_indices`` are scalar angles: wrapped differences and circular means. All other entries
    are Euclidean. Use a second instance for the measurement (``residual_z`` / ``mean_z``) when the
    measurement contains rotations, e.g. the relative rotation of a stereo-VO update.

    Parameters
    ----------
    dim : int
        Vector length.
    rotvec_blocks : iterable of int or slice
        Start indices (or 3-long slices) of rotation-vector blocks.
    angle_indices : iterable of int
        Indices of scalar wrap-around angles.
    """

    def __init__(
        self, dim: int, rotvec_blocks: Sequence[int | slice] = (), angle_indices: Sequence[int] = ()
    ):
        self.dim = int(dim)
        self.rot_slices = _as_slices(rotvec_blocks)
        self.angle_indices = [int(i) for i in angle_indices]
        used = np.zeros(self.dim, dtype=int)
        for s in self.rot_slices:
            idx = np.arange(self.dim)[s]
            if idx.size != 3:
                raise ValueError(f"rotation block {s} does not cover 3 entries of a {self.dim}-vector")
            used[idx] += 1
        for i in self.angle_indices:
            used[i] += 1
        if np.any(used > 1):
            raise ValueError("rotation blocks / angle indices overlap")

    def add(self, x, dx) -> np.ndarray:
        """``x [+] dx``: Euclidean add, ``Exp(phi) Exp(d)`` for rotation blocks, wrapped angles."""
        x = np.asarray(x, dtype=float)
        dx = np.asarray(dx, dtype=float)
        out = x + dx
        for s in self.rot_slices:
            out[s] = (Rotation.from_rotvec(x[s]) * Rotation.from_rotvec(dx[s])).as_rotvec()
        if self.angle_indices:
            out[self.angle_indices] = wrap_angle(out[self.angle_indices])
        return out

    def residual(self, a, b) -> np.ndarray:
        """``a [-] b``: ``Log(Exp(phi_b)^-1 Exp(phi_a))`` for rotation blocks, wrapped angles.

        ``a`` may be a stack of rows (k, dim): the residual of each row against ``b``."""
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        out = a - b
        for s in self.rot_slices:
            out[..., s] = (Rotation.from_rotvec(b[s]).inv() * Rotation.from_rotvec(a[..., s])).as_rotvec()
        if self.angle_indices:
            out[..., self.angle_indices] = wrap_angle(out[..., self.angle_indices])
        return out

    def mean(self, sigmas, weights) -> np.ndarray:
        """Weighted mean of rows: tangent-space rotation mean, circular angle mean, else linear."""
        sigmas = np.asarray(sigmas, dtype=float)
        w = np.asarray(weights, dtype=float)
        m = w @ sigmas
        for s in self.rot_slices:
            m[s] = rotation_mean(sigmas[:, s], w)
        if self.angle_indices:
            ang = sigmas[:, self.angle_indices]
            m[self.angle_indices] = np.arctan2(w @ np.sin(ang), w @ np.cos(ang))
        return m
