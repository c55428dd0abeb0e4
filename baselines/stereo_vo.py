"""`stereo-vo`: a classical frame-to-frame stereo visual odometry (VISO2-S style) from OpenCV primitives.

Pipeline per valid frame (all on camera 0 = left, rectified so disparity = x_left - x_right):

1. preprocessing: an impulse-noise detector (fraction of isolated 0/255 pixels) switches on a 3x3 median
   filter; a blur detector (mean gradient energy) switches tracking to a downscaled image when the image
   is so smooth that full resolution carries no extra detail (both from the current image alone);
2. the keyframe (the last valid frame that had enough stereo points) has corners (`goodFeaturesToTrack`,
   spread over a grid) triangulated from its right image: LK optical flow left -> right, kept when the
   match is on the epipolar line (|dy| small), the disparity is positive and the left -> right -> left
   round trip closes; depth = f b / d;
3. the keyframe's corners are tracked into the current left image with pyramidal LK, seeded by the
   constant-velocity prediction of their image positions, with a forward-backward check;
4. `solvePnPRansac` (keyframe 3-D points, current 2-D points) then `solvePnPRefineLM` on the inliers give
   T_cur_kf, inverted to T_kf_cur; the covariance is sigma^2 (J^T J)^-1 from the reprojection Jacobian
   (sigma from the inlier residuals, floored), inflated when inliers are few, propagated to
   (translation, rotation vector) of T_kf_cur;
5. the output is T_prev_cur = inv(T_kf_prev) T_kf_cur, where T_kf_prev is what the model already output
   since the keyframe (non-identity only after omitted or failed frames).

Omitted frames (image_valid = 0) and failed frames (too few tracks / inliers, implausible motion) output the
constant-velocity extrapolation of the last good motion with an inflated covariance and keep the keyframe,
so the next valid frame re-acquires against it. `max_lost` consecutive valid frames without a good
estimate raise `RuntimeError("lost track at frame k: ...")`. The constant velocity is the tracked motion
over the time it spans: the last interval's, or after omitted frames T_kf_cur over the time since the
keyframe (as one interval's, it held the whole correction of the extrapolation and ran away).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viobench.geometry import invert, make_pose, pose_to_vec, vec_to_pose
from viobench.model_api import Estimate, SequenceInfo, register_model

__all__ = ["StereoTracker", "StereoVO", "TrackResult", "preprocess"]


# ------------------------------------------------------------------------------------------ small helpers
def _rt_to_pose(rvec, tvec) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return make_pose(R, np.asarray(tvec, dtype=np.float64).reshape(3))


def _inv_vec(p: np.ndarray) -> np.ndarray:
    """(rvec, tvec) of T_cur_kf -> (t, rotvec) of T_kf_cur = inv(T_cur_kf)."""
    R, _ = cv2.Rodrigues(p[:3].reshape(3, 1))
    return np.concatenate([-R.T @ p[3:], -p[:3]])


def scale_motion(vec: np.ndarray, factor: float) -> np.ndarray:
    """A relative motion (t, rotvec) scaled in time (constant twist approximation)."""
    return np.asarray(vec, dtype=np.float64) * float(factor)


def impulse_fraction(img: np.ndarray) -> float:
    """Fraction of pixels that are isolated 0/255 values (salt-and-pepper), from a sub-sampled grid."""
    s = img[1:-1:2, 1:-1:2].astype(np.int16)
    left = img[1:-1:2, 0:-2:2].astype(np.int16)
    right = img[1:-1:2, 2::2].astype(np.int16)
    extreme = (s == 0) | (s == 255)
    isolated = (np.abs(s - left) > 60) & (np.abs(s - right) > 60)
    return float(np.mean(extreme & isolated))


def sharpness(img: np.ndarray) -> float:
    """Mean absolute horizontal gradient on a sub-sampled grid (gray levels per pixel)."""
    s = img[::4, ::2].astype(np.int16)
    return float(np.mean(np.abs(np.diff(s, axis=1)))) / 2.0


def preprocess(img: np.ndarray, denoise: str = "auto", impulse_threshold: float = 0.01) -> tuple[np.ndarray, bool]:
    """The image the tracker uses, and whether the median filter was applied."""
    if denoise == "always" or (denoise == "auto" and impulse_fraction(img) > impulse_threshold):
        return cv2.medianBlur(img, 3), True
    return img, False


@dataclass
class _Keyframe:
    pyr: list  # LK pyramid of the (processed, scaled) left image
    pts: np.ndarray  # (N, 2) float32 corner positions (scaled image)
    X: np.ndarray  # (N, 3) float64 points in the keyframe's camera-0 frame [m]
    scale: float  # image scale the keyframe was processed at


@dataclass
class TrackResult:
    """One measurement: T_prev_cur (4x4), the tracked T_kf_cur and its 6x6 covariance (t, rotvec), or a failure."""

    ok: bool
    T_prev_cur: np.ndarray | None = None
    covariance: np.ndarray | None = None
    n_tracked: int = 0
    n_inliers: int = 0
    reason: str = ""
    new_keyframe: bool = False
    T_kf_cur: np.ndarray | None = None  # the motion since the keyframe, which `covariance` is of


class StereoTracker:
    """The stereo front end shared by `stereo-vo`, `imu-only` (velocity initialisation) and `ukf-vio`.

    Call `measure(obs, predicted)` once per observation (`predicted`: the caller's guess of T_prev_cur,
    used to seed the optical flow), then `commit(output)` with the 4x4 T_prev_cur the caller output.
    """

    def __init__(self, K: np.ndarray, baseline_m: float, *, max_features: int = 500, grid: tuple[int, int] = (8, 4),
                 quality: float = 0.005, min_distance: int = 8, lk_window: int = 15, lk_levels: int = 3,
                 fb_threshold: float = 1.0, stereo_dy: float = 1.5, stereo_check: bool = False, min_disparity: float = 1.0,
                 ransac_px: float = 1.5, ransac_iters: int = 150, min_inliers: int = 12,
                 max_translation_m: float = 6.0, denoise: str = "auto", blur_scale: str | float = "auto",
                 sharp_threshold: float = 1.2, sigma_floor_px: float = 0.25):
        self.K = np.asarray(K, dtype=np.float64)
        self.b = float(baseline_m)
        if not self.b > 0:
            raise ValueError(f"stereo baseline must be positive, got {baseline_m}")
        self.max_features = int(max_features)
        self.grid = tuple(int(g) for g in grid)
        self.quality = float(quality)
        self.min_distance = int(min_distance)
        self.lk_window = int(lk_window)
        self.lk_levels = int(lk_levels)
        self.fb_threshold = float(fb_threshold)
        self.stereo_dy = float(stereo_dy)
        self.stereo_check = bool(stereo_check)
        self.min_disparity = float(min_disparity)
        self.ransac_px = float(ransac_px)
        self.ransac_iters = int(ransac_iters)
        self.min_inliers = int(min_inliers)
        self.max_translation_m = float(max_translation_m)
        self.denoise = denoise
        self.blur_scale = blur_scale
        self.sharp_threshold = float(sharp_threshold)
        self.sigma_floor_px = float(sigma_floor_px)
        self._crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
        self.reset()

    def reset(self) -> None:
        self.kf: _Keyframe | None = None
        self.T_kf_prev = np.eye(4)
        self._pending: _Keyframe | None = None
        self.last = TrackResult(False, reason="not started")

    # ------------------------------------------------------------------ per-image work
    def _scale_for(self, den: np.ndarray) -> float:
        """The processing scale for a (denoised) image: coarse when blur has removed the fine detail."""
        if self.blur_scale == "auto":
            sh = sharpness(den)
            return 1.0 if sh >= self.sharp_threshold else (0.5 if sh >= 0.5 * self.sharp_threshold else 0.25)
        return float(self.blur_scale)

    def _prep(self, img: np.ndarray, scale: float) -> np.ndarray:
        if scale != 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        return img

    def _pyr(self, img: np.ndarray) -> list:
        # OpenCV's Python binding takes images, not prebuilt pyramids (OpenCV 5): LK builds them itself
        return img

    def _detect(self, img: np.ndarray) -> np.ndarray:
        h, w = img.shape
        gx, gy = self.grid
        per = max(4, self.max_features // (gx * gy))
        out = []
        md = max(3, int(round(self.min_distance * (w / 1226.0 if w < 1226 else 1.0))))
        for i in range(gx):
            x0, x1 = i * w // gx, (i + 1) * w // gx
            for j in range(gy):
                y0, y1 = j * h // gy, (j + 1) * h // gy
                c = cv2.goodFeaturesToTrack(img[y0:y1, x0:x1], per, self.quality, md, blockSize=5)
                if c is not None:
                    out.append(c.reshape(-1, 2) + np.array([x0, y0], dtype=np.float32))
        if not out:
            return np.zeros((0, 2), np.float32)
        return np.concatenate(out).astype(np.float32)

    def _stereo(self, pyr_l: list, img_r: np.ndarray, pts: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
        if len(pts) == 0:
            return pts, np.zeros((0, 3))
        pyr_r = self._pyr(img_r)
        win = (self.lk_window, self.lk_window)
        guess = pts.copy()
        guess[:, 0] -= 5.0 * scale  # a small prior disparity
        pr, st, _ = cv2.calcOpticalFlowPyrLK(pyr_l, pyr_r, pts, guess.copy(), winSize=win, maxLevel=self.lk_levels,
                                             criteria=self._crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ok = st.ravel() == 1
        if self.stereo_check:  # right -> left round trip (the epipolar |dy| test below usually suffices)
            pb, st2, _ = cv2.calcOpticalFlowPyrLK(pyr_r, pyr_l, pr, pts.copy(), winSize=win,
                                                  maxLevel=self.lk_levels, criteria=self._crit,
                                                  flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            ok &= (st2.ravel() == 1) & (np.linalg.norm(pb - pts, axis=1) < self.fb_threshold * max(scale, 0.5))
        ok &= np.abs(pr[:, 1] - pts[:, 1]) < self.stereo_dy * max(scale, 0.5)
        d = (pts[:, 0] - pr[:, 0]) / scale  # disparity in native pixels
        ok &= d > self.min_disparity
        pts, d = pts[ok], d[ok]
        fx, cx, fy, cy = self.K[0, 0], self.K[0, 2], self.K[1, 1], self.K[1, 2]
        Z = fx * self.b / d
        u, v = pts[:, 0] / scale, pts[:, 1] / scale
        X = np.stack([(u - cx) * Z / fx, (v - cy) * Z / fy, Z], axis=1)
        return pts, X

    def _make_keyframe(self, left: np.ndarray, right: np.ndarray, scale: float, pyr: list | None = None) -> _Keyframe | None:
        if pyr is None:
            pyr = self._pyr(left)
        pts = self._detect(left)
        pts, X = self._stereo(pyr, right, pts, scale)
        if len(pts) < self.min_inliers:
            return None
        return _Keyframe(pyr, pts.astype(np.float32), X, scale)

    # ------------------------------------------------------------------ tracking
    def _track(self, kf: _Keyframe, pyr_c: list, predicted_T_kf_cur: np.ndarray) -> TrackResult:
        s = kf.scale
        # seed: project the keyframe points with the predicted motion
        T_cur_kf = invert(predicted_T_kf_cur)
        Xc = kf.X @ T_cur_kf[:3, :3].T + T_cur_kf[:3, 3]
        guess = kf.pts.copy()
        front = Xc[:, 2] > 0.5
        proj = (Xc[front] @ self.K.T)
        guess[front] = (proj[:, :2] / proj[:, 2:3] * s).astype(np.float32)
        h, w = pyr_c.shape[:2]
        inside = (guess[:, 0] >= 0) & (guess[:, 0] < w) & (guess[:, 1] >= 0) & (guess[:, 1] < h)
        guess[~inside] = kf.pts[~inside]
        win = (self.lk_window, self.lk_window)
        pc, st, _ = cv2.calcOpticalFlowPyrLK(kf.pyr, pyr_c, kf.pts, guess, winSize=win, maxLevel=self.lk_levels,
                                             criteria=self._crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(pyr_c, kf.pyr, pc, kf.pts.copy(), winSize=win, maxLevel=self.lk_levels,
                                              criteria=self._crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ok = (st.ravel() == 1) & (st2.ravel() == 1)
        ok &= np.linalg.norm(pb - kf.pts, axis=1) < self.fb_threshold * max(s, 0.5)
        ok &= (pc[:, 0] >= 0) & (pc[:, 0] < w) & (pc[:, 1] >= 0) & (pc[:, 1] < h)
        n = int(ok.sum())
        if n < self.min_inliers:
            return TrackResult(False, n_tracked=n, reason=f"only {n} features tracked")
        X = kf.X[ok]
        uv = pc[ok].astype(np.float64) / s
        rv0, _ = cv2.Rodrigues(T_cur_kf[:3, :3])
        try:
            good, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, self.K, None, rvec=rv0.copy(),
                                                       tvec=T_cur_kf[:3, 3].reshape(3, 1).copy(),
                                                       useExtrinsicGuess=False, iterationsCount=self.ransac_iters,
                                                       reprojectionError=self.ransac_px / max(s, 0.5),
                                                       confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
        except cv2.error as e:  # degenerate point sets
            return TrackResult(False, n_tracked=n, reason=f"PnP failed ({e.msg if hasattr(e, 'msg') else e})")
        if not good or inl is None or len(inl) < self.min_inliers:
            m = 0 if inl is None else len(inl)
            return TrackResult(False, n_tracked=n, n_inliers=m, reason=f"only {m} PnP inliers of {n} tracks")
        inl = inl.ravel()
        Xi, ui = X[inl], uv[inl]
        rvec, tvec = cv2.solvePnPRefineLM(Xi, ui, self.K, None, rvec, tvec)
        proj, J = cv2.projectPoints(Xi, rvec, tvec, self.K, None)
        res = (proj.reshape(-1, 2) - ui).ravel()
        m = len(inl)
        sigma2 = max(float(res @ res) / max(2 * m - 6, 1), (self.sigma_floor_px / max(s, 0.5)) ** 2)
        J = J[:, :6]
        try:
            cov_rt = sigma2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            return TrackResult(False, n_tracked=n, n_inliers=m, reason="singular PnP information matrix")
        p = np.concatenate([rvec.ravel(), tvec.ravel()])
        # Jacobian of (rvec, tvec of T_cur_kf) -> (t, rotvec of T_kf_cur), by central differences
        f0 = _inv_vec(p)
        A = np.empty((6, 6))
        for i in range(6):
            dp = np.zeros(6)
            dp[i] = 1e-6
            A[:, i] = (_inv_vec(p + dp) - _inv_vec(p - dp)) / 2e-6
        cov = A @ cov_rt @ A.T
        cov *= max(1.0, (60.0 / m)) ** 2  # few inliers: trust less
        cov += np.diag([1e-4] * 3 + [1e-6] * 3)  # model error floor (1 cm, 1 mrad)
        T_kf_cur = _rt_to_pose(f0[3:], f0[:3])
        T_kf_cur[:3, 3] = f0[:3]
        if not np.all(np.isfinite(T_kf_cur)) or not np.all(np.isfinite(cov)):
            return TrackResult(False, n_tracked=n, n_inliers=m, reason="non-finite PnP result")
        return TrackResult(True, T_kf_cur, 0.5 * (cov + cov.T), n, m)

    # ------------------------------------------------------------------ public API
    def measure(self, obs: dict, predicted_T_prev_cur: np.ndarray) -> TrackResult:
        """Track the current observation; returns T_prev_cur (prev = the previous observation)."""
        self._pending = None
        if int(obs.get("image_valid", 1)) == 0:
            self.last = TrackResult(False, reason="frame omitted")
            return self.last
        left_raw = preprocess(obs["image"], self.denoise)[0]
        right_raw = preprocess(obs["image_right"], self.denoise)[0]
        new_scale = self._scale_for(left_raw)
        scale = self.kf.scale if self.kf is not None else new_scale
        left = self._prep(left_raw, scale)
        pyr = self._pyr(left)
        res = TrackResult(False, reason="no keyframe yet")
        if self.kf is not None:
            res = self._track(self.kf, pyr, self.T_kf_prev @ predicted_T_prev_cur)
            if res.ok:
                T_prev_cur = invert(self.T_kf_prev) @ res.T_prev_cur
                if np.linalg.norm(T_prev_cur[:3, 3]) > self.max_translation_m:
                    res = TrackResult(False, n_tracked=res.n_tracked, n_inliers=res.n_inliers,
                                      reason=f"implausible motion {np.linalg.norm(T_prev_cur[:3, 3]):.1f} m")
                else:
                    res.T_kf_cur, res.T_prev_cur = res.T_prev_cur, T_prev_cur
        # the current frame becomes the next keyframe when it has enough stereo points
        if new_scale != scale:
            left = self._prep(left_raw, new_scale)
            pyr = None
        right = self._prep(right_raw, new_scale)
        self._pending = self._make_keyframe(left, right, new_scale, pyr)
        res.new_keyframe = self._pending is not None
        self.last = res
        return res

    def commit(self, T_prev_cur_output: np.ndarray) -> None:
        """Tell the tracker what was output for this observation (keeps T_kf_prev consistent)."""
        if self._pending is not None:
            self.kf = self._pending
            self.T_kf_prev = np.eye(4)
        else:
            self.T_kf_prev = self.T_kf_prev @ T_prev_cur_output
        self._pending = None


# ------------------------------------------------------------------------------------------ the model
@register_model("stereo-vo", requires=("stereo",),
                description="Frame-to-frame stereo VO: LK tracking, stereo triangulation, PnP-RANSAC (VISO2-S style)")
class StereoVO:
    """Frame-to-frame stereo visual odometry; constant velocity over omitted / failed frames.

    Parameters: `max_features` (500), `ransac_px` (1.5 px), `min_inliers` (12), `max_lost` (50 consecutive
    valid frames without an estimate before "lost track"), `denoise` ("auto" | "always" | "never"),
    `blur_scale` ("auto" or a fixed image scale), `fail_inflation` (covariance factor per failed frame);
    the remaining `StereoTracker` keywords pass through `tracker`.
    """

    def __init__(self, max_features: int = 500, ransac_px: float = 1.5, min_inliers: int = 12, max_lost: int = 50,
                 denoise: str = "auto", blur_scale: str | float = "auto", fail_inflation: float = 4.0,
                 tracker: dict | None = None):
        self.cfg = dict(max_features=max_features, ransac_px=ransac_px, min_inliers=min_inliers, denoise=denoise,
                        blur_scale=blur_scale, **(tracker or {}))
        self.max_lost = int(max_lost)
        self.fail_inflation = float(fail_inflation)
        self.tracker: StereoTracker | None = None

    def reset(self, info: SequenceInfo, seed: int) -> None:
        if not info.stereo:
            raise ValueError("stereo-vo needs stereo observations (image_right); make the env with stereo=True")
        self.tracker = StereoTracker(info.K, info.baseline_m, **self.cfg)
        self.vel = np.zeros(6)  # last good motion per second (t, rotvec)
        self.vel_cov = np.diag([1.0] * 3 + [0.01] * 3)  # per-frame covariance of that motion
        self.t_prev: float | None = None
        self.t_kf: float | None = None  # the time of the tracker's keyframe
        self.lost = 0
        self.n_failed = 0
        self.reasons: list[tuple[int, str]] = []

    def step(self, obs: dict) -> Estimate:
        t = float(obs["t"])
        dt = 0.1 if self.t_prev is None else max(t - self.t_prev, 1e-3)
        first, t_last = self.t_prev is None, self.t_prev
        self.t_prev = t
        pred_vec = self.vel * dt
        pred = vec_to_pose(pred_vec)
        res = self.tracker.measure(obs, pred)
        if res.ok:
            out = res.T_prev_cur
            vec = pose_to_vec(out)
            cov = res.covariance
            if self.t_kf is None or self.t_kf == t_last:  # the keyframe is the last frame
                self.vel = vec / dt
            else:  # the motion since an older keyframe, over the time since it (frames omitted between)
                self.vel = pose_to_vec(res.T_kf_cur) / max(t - self.t_kf, 1e-3)
            self.vel_cov = cov
            self.lost = 0
        else:
            vec, out = pred_vec, pred
            infl = self.fail_inflation * (1 + self.lost)
            cov = self.vel_cov * infl + np.diag([(0.2 * np.linalg.norm(pred_vec[:3])) ** 2 + 0.01] * 3 + [1e-4] * 3)
            if not first:
                self.n_failed += 1
                if int(obs.get("image_valid", 1)) == 1:
                    self.lost += 1
                    self.reasons.append((int(obs["index"]), res.reason))
            if self.lost > self.max_lost:
                raise RuntimeError(f"lost track at frame {int(obs['index'])}: {self.lost} consecutive valid frames "
                                   f"without a visual estimate (last: {res.reason})")
        self.tracker.commit(out)
        if res.new_keyframe:
            self.t_kf = t
        return Estimate(np.asarray(vec, dtype=np.float64), np.asarray(cov, dtype=np.float64))
