"""A generic Unscented Kalman Filter (UKF) with per-step (adaptive) noise covariances.

This follows the UKF section of the paper ("Uncertainty-aware adaptive sensor fusion", Method,
"Unscented Kalman Filter" and Algorithm 1). With state dimension ``n``:

* sigma points   X = [x, x + sqrt((n + kappa) P)_i, x - sqrt((n + kappa) P)_i],  i = 1..n
* spread         kappa = alpha^2 (n + gamma) - n   (gamma: secondary scaling, typically 1)
* weights        W0m = kappa / (n + kappa)
                 W0c = kappa / (n + kappa) + (1 - alpha^2 + beta)     (beta = 2 for Gaussians)
                 Wim = Wic = 1 / (2 (n + kappa)),  i = 1..2n
* prediction     x- = sum_i W_i^m f(X_i, u),  P- = sum_i W_i^c (f(X_i) - x-)(f(X_i) - x-)^T + Q
* update         sigma points are re-drawn from (x-, P-);  Y_i = g(X_i);  y^ = sum W^m Y_i
                 P_y = sum W^c (Y_i - y^)(Y_i - y^)^T + R,  P_xy = sum W^c (X_i - x-)(Y_i - y^)^T
                 K = P_xy P_y^-1,  v = z - y^,  x = x- + K v,  P = P- - K P_y K^T

The paper's ``kappa`` is Van der Merwe's ``lambda`` for scaled sigma points and the paper's
``gamma`` is what filterpy calls ``kappa`` (``MerweScaledSigmaPoints(n, alpha, beta, kappa=gamma)``).

Adaptive noise: ``predict(Q=...)`` and ``update(R=...)`` override the filter's Q / R for that one
call only (the stored defaults are left unchanged), so a learned model can feed a process noise from
the inertial branch's uncertainty and a measurement noise from the fused estimate's uncertainty.

States containing rotations: pass ``add_x`` / ``residual_x`` / ``mean_x`` (and the ``_z`` pair for
measurements). :class:`viobench.ukf_ops.RotationStateOps` bundles them for a state that stores rotations as
rotation vectors and/or wrap-around angles, with the covariance living in the tangent space at
the mean (right perturbation ``R = R_mean Exp(delta)``). :func:`viobench.ukf_ops.rotation_mean` is the weighted mean
of rotations on the tangent space; unlike ``scipy.spatial.transform.Rotation.mean`` it accepts the
negative W0 weights of scaled sigma points.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.linalg

__all__ = [
    "UKFNumericalError",
    "SigmaPoints",
    "UnscentedKalmanFilter",
]

_LOG_2PI = float(np.log(2.0 * np.pi))


class UKFNumericalError(ValueError):
    """Bad input or a numerical breakdown (non-finite values, non-positive-definite matrices)."""


# --------------------------------------------------------------------------------------------
# Small numerical helpers
# --------------------------------------------------------------------------------------------


def _symmetrise(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


def _jitter_for(M: np.ndarray) -> float:
    scale = float(np.max(np.abs(np.diag(M)))) if M.size else 0.0
    return max(scale, 1.0) * 1e-9


def _cholesky_lower(M: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
    """Lower Cholesky factor L (L L^T = M) and whether the jitter retry was needed.

    On failure this tries once more with a small diagonal jitter (1e-9 * max(1, max|diag M|)),
    applied to the factorised copy only; the caller's matrix is not modified. A second failure
    raises :class:`UKFNumericalError` naming ``what``.
    """
    if not np.all(np.isfinite(M)):
        raise UKFNumericalError(f"{what}: matrix contains non-finite values (NaN/inf)")
    try:
        return scipy.linalg.cholesky(M, lower=True, check_finite=False), False
    except np.linalg.LinAlgError:
        pass
    eps = _jitter_for(M)
    try:
        L = scipy.linalg.cholesky(M + eps * np.eye(M.shape[0]), lower=True, check_finite=False)
        return L, True
    except np.linalg.LinAlgError:
        min_eig = float(np.min(np.linalg.eigvalsh(_symmetrise(M))))
        raise UKFNumericalError(
            f"{what}: matrix is not positive definite (smallest eigenvalue {min_eig:.3e}; "
            f"a jitter of {eps:.1e} on the diagonal did not help)"
        ) from None


def _as_cov(M, dim: int, name: str, what: str) -> np.ndarray:
    """A (dim, dim) covariance from a matrix, a 1-D diagonal or a scalar; validated."""
    A = np.asarray(M, dtype=float)
    if A.ndim == 0:
        A = np.eye(dim) * float(A)
    elif A.ndim == 1:
        if A.shape != (dim,):
            raise UKFNumericalError(f"{what}: {name} diagonal has shape {A.shape}, expected ({dim},)")
        A = np.diag(A)
    if A.shape != (dim, dim):
        raise UKFNumericalError(f"{what}: {name} has shape {A.shape}, expected ({dim}, {dim})")
    if not np.all(np.isfinite(A)):
        raise UKFNumericalError(f"{what}: {name} contains non-finite values (NaN/inf)")
    scale = max(float(np.max(np.abs(A))), 1e-300)
    if not np.allclose(A, A.T, rtol=0.0, atol=1e-9 * scale):
        raise UKFNumericalError(f"{what}: {name} is not symmetric")
    min_eig = float(np.min(np.linalg.eigvalsh(_symmetrise(A))))
    if min_eig < -1e-12 * scale:
        raise UKFNumericalError(
            f"{what}: {name} is not positive semi-definite (smallest eigenvalue {min_eig:.3e})"
        )
    return A.copy()


def _as_vec(v, dim: int, name: str, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim == 0 and dim == 1:
        a = a.reshape(1)
    a = a.reshape(-1) if a.ndim == 2 and 1 in a.shape else a
    if a.shape != (dim,):
        raise UKFNumericalError(f"{what}: {name} has shape {np.shape(v)}, expected ({dim},)")
    if not np.all(np.isfinite(a)):
        raise UKFNumericalError(f"{what}: {name} contains non-finite values (NaN/inf): {a}")
    return a.copy()


# --------------------------------------------------------------------------------------------
# Sigma points
# --------------------------------------------------------------------------------------------


class SigmaPoints:
    """Scaled sigma points and weights, in the paper's notation.

    Parameters
    ----------
    n : int
        State dimension ``n``.
    alpha : float
        Spread ``alpha`` of the sigma points around the mean (small positive, e.g. 1e-3).
    beta : float
        ``beta``: prior knowledge of the distribution; 2 is optimal for Gaussians.
    gamma : float
        Secondary scaling ``gamma`` (typically 1). ``n + gamma`` must be positive.

    Attributes
    ----------
    kappa : float
        The paper's ``kappa = alpha^2 (n + gamma) - n`` (Van der Merwe's ``lambda``).
    Wm, Wc : ndarray, shape (2n+1,)
        Mean and covariance weights ``W_i^m``, ``W_i^c``. ``Wm`` sums to one; ``W0m`` (and ``W0c``)
        are negative whenever ``alpha^2 (n + gamma) < n``, e.g. for the default alpha.

    Matrix square root convention: ``sqrt((n + kappa) P)`` is the lower-triangular Cholesky factor
    ``L`` with ``L L^T = (n + kappa) P``, and the sigma points use its *columns*:
    ``X_i = x + L[:, i-1]`` and ``X_{n+i} = x - L[:, i-1]``. The columns of ``L`` are the rows of the
    upper factor ``U = L^T`` (``U^T U = (n + kappa) P``) used by filterpy, so points and ordering
    match ``filterpy.kalman.MerweScaledSigmaPoints(n, alpha, beta, kappa=gamma)``.
    """

    def __init__(self, n: int, alpha: float = 1e-3, beta: float = 2.0, gamma: float = 1.0):
        n = int(n)
        if n < 1:
            raise ValueError(f"state dimension n must be >= 1, got {n}")
        if not (np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha must be a positive finite number, got {alpha}")
        if not (np.isfinite(beta) and np.isfinite(gamma)):
            raise ValueError(f"beta and gamma must be finite, got beta={beta}, gamma={gamma}")
        if n + gamma <= 0:
            raise ValueError(f"n + gamma must be positive (n={n}, gamma={gamma})")
        self.n = n
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.gamma = float(gamma)
        self.kappa = self.alpha**2 * (n + self.gamma) - n
        c = 1.0 / (2.0 * (n + self.kappa))
        self.Wm = np.full(2 * n + 1, c)
        self.Wc = np.full(2 * n + 1, c)
        self.Wm[0] = self.kappa / (n + self.kappa)
        self.Wc[0] = self.kappa / (n + self.kappa) + (1.0 - self.alpha**2 + self.beta)
        self.jittered = False

    @property
    def num_sigmas(self) -> int:
        """Number of sigma points, ``2n + 1``."""
        return 2 * self.n + 1

    def weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the mean and covariance weights ``(Wm, Wc)``, each of shape (2n+1,)."""
        return self.Wm.copy(), self.Wc.copy()

    def sqrt(self, P: np.ndarray, what: str = "sigma points") -> np.ndarray:
        """``L`` with ``L L^T = (n + kappa) P`` (lower Cholesky; one jitter retry, then raise).

        Sets ``self.jittered`` to whether the jitter retry was needed.
        """
        L, self.jittered = _cholesky_lower((self.n + self.kappa) * np.asarray(P, dtype=float), what)
        return L

    def sigma_points(
        self,
        x: np.ndarray,
        P: np.ndarray,
        add: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        what: str = "sigma points",
    ) -> np.ndarray:
        """Sigma points as the rows of a (2n+1, n) array: ``[x, x + L_i, x - L_i]``.

        ``add(x, dx)`` is the state "plus" (``x [+] dx``) for states on a manifold; plain addition by
        default. ``what`` names the caller in error messages.
        """
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.n,):
            raise UKFNumericalError(f"{what}: x has shape {x.shape}, expected ({self.n},)")
        L = self.sqrt(P, what)
        n = self.n
        sigmas = np.empty((2 * n + 1, n))
        sigmas[0] = x
        if add is None:
            sigmas[1 : n + 1] = x + L.T
            sigmas[n + 1 :] = x - L.T
        else:
            for i in range(n):
                sigmas[i + 1] = add(x, L[:, i])
                sigmas[n + i + 1] = add(x, -L[:, i])
        return sigmas

    def __repr__(self) -> str:
        return (
            f"SigmaPoints(n={self.n}, alpha={self.alpha}, beta={self.beta}, gamma={self.gamma}; "
            f"kappa={self.kappa:.6g})"
        )


# --------------------------------------------------------------------------------------------
# Unscented transform
# --------------------------------------------------------------------------------------------


def _unscented_transform(sigmas, Wm, Wc, noise, mean_fn, residual_fn, vectorized=False):
    """Weighted mean and covariance (+ noise) of transformed sigma points (rows of ``sigmas``)."""
    if mean_fn is None:
        # sum_i Wm_i X_i, written about X_0 (the weights sum to one): for small alpha the weights
        # are ~1/alpha^2 with alternating sign, and this form avoids that cancellation.
        mean = sigmas[0] + Wm[1:] @ (sigmas[1:] - sigmas[0])
    else:
        mean = np.asarray(mean_fn(sigmas, Wm), dtype=float).reshape(-1)
    if residual_fn is None:
        d = sigmas - mean
    elif vectorized:
        d = np.asarray(residual_fn(sigmas, mean), dtype=float)
    else:
        d = np.array([residual_fn(s, mean) for s in sigmas], dtype=float)
    cov = (d.T * Wc) @ d
    if noise is not None:
        cov = cov + noise
    return mean, cov, d


# --------------------------------------------------------------------------------------------
# The filter
# --------------------------------------------------------------------------------------------


class UnscentedKalmanFilter:
    """Unscented Kalman Filter with per-call process / measurement noise overrides.

    Parameters
    ----------
    dim_x, dim_z : int
        State and measurement dimensions.
    fx : callable ``fx(x, u, **fx_kwargs) -> x_next``
        Process model f, applied to each sigma point (``u`` is whatever ``predict`` was given, or
        ``None``).
    hx : callable ``hx(x, **hx_kwargs) -> z``
        Measurement model g, applied to each sigma point.
    points : SigmaPoints
        Sigma-point scheme with ``points.n == dim_x``.
    x0, P0 : initial state ``x_0`` and covariance ``P_0``.
    Q, R : default process and measurement noise covariances (matrix, 1-D diagonal or scalar).
    residual_x, residual_z : callable ``(a, b) -> a [-] b``, optional
        State / measurement differences (e.g. wrapping angles). Default: ``a - b``.
    mean_x, mean_z : callable ``(sigmas, weights) -> mean``, optional
        Weighted means of sigma points (rows). Default: ``weights @ sigmas``. Must accept negative
        weights (W0 < 0 for small alpha).
    add_x : callable ``(x, dx) -> x [+] dx``, optional
        State "plus", used to place sigma points and to apply the correction ``K v``. Default
        ``x + dx``. For rotation-vector states use :class:`RotationStateOps`.
    vectorized : bool
        ``fx`` and ``hx`` take all sigma points at once (the (2n+1, n) array, returning one row per
        point), and ``residual_x`` / ``residual_z`` take a stack of rows as their first argument as well
        as one vector. Default False: one call per sigma point.

    Attributes after a step: ``x``, ``P``; ``x_prior``, ``P_prior`` (after ``predict``); ``x_post``,
    ``P_post``, ``K``, ``y`` (innovation v), ``S`` (``P_y``), ``Pxz``, ``z``, ``zp`` (predicted
    measurement), ``log_likelihood``, ``mahalanobis``; ``sigmas_f`` (propagated sigma points),
    ``sigmas_x`` / ``sigmas_h`` (update-step sigma points and their images); ``step`` (number of
    ``predict`` calls) and ``n_jitter`` (Cholesky factorisations that needed the jitter retry).
    ``P`` is symmetrised after every predict and update.
    """

    def __init__(
        self,
        dim_x: int,
        dim_z: int,
        fx: Callable[..., np.ndarray],
        hx: Callable[..., np.ndarray],
        points: SigmaPoints,
        x0,
        P0,
        Q,
        R,
        residual_x: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        residual_z: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        mean_x: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        mean_z: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        add_x: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        vectorized: bool = False,
    ):
        self.dim_x = int(dim_x)
        self.dim_z = int(dim_z)
        if points.n != self.dim_x:
            raise ValueError(f"points.n = {points.n} does not match dim_x = {self.dim_x}")
        self.fx = fx
        self.hx = hx
        self.points = points
        self.Wm, self.Wc = points.weights()
        self.residual_x = residual_x
        self.residual_z = residual_z
        self.mean_x = mean_x
        self.mean_z = mean_z
        self.add_x = add_x
        self.vectorized = bool(vectorized)
        what = "initialisation"
        self.x = _as_vec(x0, self.dim_x, "x0", what)
        self.P = _symmetrise(_as_cov(P0, self.dim_x, "P0", what))
        self.Q = _as_cov(Q, self.dim_x, "Q", what)
        self.R = _as_cov(R, self.dim_z, "R", what)
        # Fails early (with a clear message) if P0 is not positive definite.
        _cholesky_lower(self.P, f"{what}: P0")  # jitter allowed, as for every later P

        self.step = 0
        self.n_jitter = 0
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
        self.K = np.zeros((self.dim_x, self.dim_z))
        self.y = np.zeros(self.dim_z)
        self.S = np.zeros((self.dim_z, self.dim_z))
        self.Pxz = np.zeros((self.dim_x, self.dim_z))
        self.z: np.ndarray | None = None
        self.zp = np.zeros(self.dim_z)
        self.log_likelihood = float("nan")
        self.mahalanobis = float("nan")
        self.sigmas_f = np.zeros((points.num_sigmas, self.dim_x))
        self.sigmas_x = np.zeros((points.num_sigmas, self.dim_x))
        self.sigmas_h = np.zeros((points.num_sigmas, self.dim_z))

    # ---- internals ------------------------------------------------------------------------

    def _sigmas(self, what: str) -> np.ndarray:
        sigmas = self.points.sigma_points(self.x, self.P, self.add_x, what=f"{what}: P")
        self.n_jitter += int(self.points.jittered)
        return sigmas

    def _propagate(self, sigmas: np.ndarray, u, what: str, fx_kwargs: dict) -> np.ndarray:
        """fx of every sigma point, as rows."""
        if self.vectorized:
            out = np.asarray(self.fx(sigmas, u, **fx_kwargs), dtype=float)
            if out.shape != sigmas.shape:
                raise UKFNumericalError(f"{what}: vectorized fx returned shape {out.shape}, expected {sigmas.shape}")
            return out
        out = np.empty_like(sigmas)
        for i, s in enumerate(sigmas):
            fs = np.asarray(self.fx(s, u, **fx_kwargs), dtype=float).reshape(-1)
            if fs.shape != (self.dim_x,):
                raise UKFNumericalError(
                    f"{what}: fx returned shape {fs.shape} for sigma point {i}, expected ({self.dim_x},)"
                )
            out[i] = fs
        return out

    def _measure(self, sigmas: np.ndarray, what: str, hx_kwargs: dict) -> np.ndarray:
        """hx of every sigma point, as rows."""
        if self.vectorized:
            sig_h = np.asarray(self.hx(sigmas, **hx_kwargs), dtype=float)
            if sig_h.shape != (len(sigmas), self.dim_z):
                raise UKFNumericalError(f"{what}: vectorized hx returned shape {sig_h.shape}, "
                                        f"expected ({len(sigmas)}, {self.dim_z})")
            return sig_h
        hs = []
        for i, s in enumerate(sigmas):
            h = np.asarray(self.hx(s, **hx_kwargs), dtype=float).reshape(-1)
            if h.shape != (self.dim_z,):
                raise UKFNumericalError(
                    f"{what}: hx returned shape {h.shape} for sigma point {i}, expected ({self.dim_z},)"
                )
            hs.append(h)
        return np.array(hs)

    def _add(self, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        return x + dx if self.add_x is None else np.asarray(self.add_x(x, dx), dtype=float)

    # ---- public API -----------------------------------------------------------------------

    def predict(self, u=None, Q=None, **fx_kwargs) -> tuple[np.ndarray, np.ndarray]:
        """Prediction step: propagate sigma points through ``fx(x, u, **fx_kwargs)``.

        ``Q`` overrides the process noise for this call only (adaptive Q). Returns ``(x, P)``, the
        prior, also stored as ``x_prior`` / ``P_prior``.
        """
        self.step += 1
        what = f"step {self.step} predict"
        Qk = self.Q if Q is None else _as_cov(Q, self.dim_x, "Q", what)
        sigmas = self._sigmas(what)
        out = self._propagate(sigmas, u, what, fx_kwargs)
        if not np.all(np.isfinite(out)):
            raise UKFNumericalError(f"{what}: fx returned non-finite values (NaN/inf)")
        x, P, _ = _unscented_transform(out, self.Wm, self.Wc, Qk, self.mean_x, self.residual_x, self.vectorized)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise UKFNumericalError(f"{what}: predicted mean/covariance is non-finite")
        self.sigmas_f = out
        self.x = x
        self.P = _symmetrise(P)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()
        return self.x, self.P

    def update(self, z, R=None, **hx_kwargs) -> tuple[np.ndarray, np.ndarray]:
        """Measurement update with ``z`` through ``hx(x, **hx_kwargs)``.

        Sigma points are re-drawn from the current (predicted) ``x``, ``P`` as in the paper.
        ``R`` overrides the measurement noise for this call only (adaptive R). ``z=None`` means no
        measurement (e.g. a dropped frame): the state is left as it is. Returns ``(x, P)``.
        """
        what = f"step {self.step} update"
        if z is None:
            self.z = None
            self.x_post = self.x.copy()
            self.P_post = self.P.copy()
            return self.x, self.P
        z = _as_vec(z, self.dim_z, "measurement z", what)
        Rk = self.R if R is None else _as_cov(R, self.dim_z, "R", what)

        sigmas = self._sigmas(what)
        sig_h = self._measure(sigmas, what, hx_kwargs)
        if not np.all(np.isfinite(sig_h)):
            raise UKFNumericalError(f"{what}: hx returned non-finite values (NaN/inf)")

        zp, S, dz = _unscented_transform(sig_h, self.Wm, self.Wc, Rk, self.mean_z, self.residual_z, self.vectorized)
        S = _symmetrise(S)
        if self.residual_x is None:
            dx = sigmas - self.x
        elif self.vectorized:
            dx = np.asarray(self.residual_x(sigmas, self.x), dtype=float)
        else:
            dx = np.array([self.residual_x(s, self.x) for s in sigmas], dtype=float)
        Pxz = (dx.T * self.Wc) @ dz

        Ls, jittered = _cholesky_lower(S, f"{what}: innovation covariance S")
        self.n_jitter += int(jittered)
        # K = Pxz S^-1  <=>  S K^T = Pxz^T
        K = scipy.linalg.cho_solve((Ls, True), Pxz.T, check_finite=False).T
        y = z - zp if self.residual_z is None else np.asarray(self.residual_z(z, zp), dtype=float)

        x = self._add(self.x, K @ y)
        P = _symmetrise(self.P - K @ S @ K.T)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            raise UKFNumericalError(f"{what}: posterior mean/covariance is non-finite")

        w = scipy.linalg.solve_triangular(Ls, y, lower=True, check_finite=False)
        maha2 = float(w @ w)
        logdet = 2.0 * float(np.sum(np.log(np.diag(Ls))))
        self.log_likelihood = -0.5 * (maha2 + logdet + self.dim_z * _LOG_2PI)
        self.mahalanobis = float(np.sqrt(maha2))

        self.sigmas_x = sigmas
        self.sigmas_h = sig_h
        self.zp = zp
        self.S = S
        self.Pxz = Pxz
        self.K = K
        self.y = y
        self.z = z
        self.x = x
        self.P = P
        self.x_post = x.copy()
        self.P_post = P.copy()
        return self.x, self.P
