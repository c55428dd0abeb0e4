"""The proposed model as a viobench model: network + MC dropout + the paper's UKF (Algorithm 1).

Registered names (all need trained weights, see docs/TRAINING.md): `proposed` (adaptive fusion, uncertainty
loss: the full model) and the Table 3 variants `proposed-standard-fusion`, `proposed-adaptive-fusion`,
`proposed-uncertainty-loss`, `proposed-vision-only`.

Per frame (`ProposedVio.step`):

1. Input. The env gives native-size images; the model resizes them itself to the config's resolution
   (`viobench.baselines.training.prepare_image`: cv2.INTER_AREA, the same call the training data goes
   through), so corruptions act on native images as they do for every other model, and no runner setting
   is needed. The previous valid frame is kept; the pair (previous, current) and the IMU window enter the
   network.
2. Network, with MC dropout: `mc_samples` passes (config field, default `ProposedConfig.mc_samples` = 20)
   batched in one forward pass (`ProposedNet.forward(..., repeat=N)`: BatchNorm in eval mode, dropout on;
   the conv trunk holds no dropout, so it runs once). For each sample the Euler output is converted to a
   rotation vector; the fused estimate is the sample mean (translation mean, rotation
   `viobench.ukf_ops.rotation_mean`), its covariance diag(epistemic variance over the samples + aleatoric
   exp(s)/3). The inertial branch's auxiliary head (adaptive fusion only) gives the same for the IMU alone.
3. UKF (`viobench.ukf.UnscentedKalmanFilter`), config `process`:
   - `"imu"` (default for the variants with an IMU; Algorithm 1's x_t^- = f_process(x_{t-1}, u_{t-1})
     with u the IMU): the 18-d state of `viobench.baselines.imu_state` (this frame interval's motion as a
     stochastic clone, velocity, gravity, gyro and accel biases), predicted by integrating the IMU
     window, updated by the fused network estimate z (camera-0 relative pose) with R = its covariance
     (aleatoric + epistemic) x `r_scale`. The velocity and the biases carry memory across frames, so the
     filter averages the network's frame-to-frame noise, and rotation comes mostly from the gyro. A
     measurement whose squared Mahalanobis distance exceeds `gate` (default None: no gate) is skipped.
     Needs `T_cam0_imu` in the sequence's calibration.
   - `"branch"` (the only choice for `proposed-vision-only`): a 6-d state x = the camera-0 relative
     motion of the current frame interval, translation + rotation vector (`RotationStateOps`); predict
     driven by the inertial branch's estimate u, f(x, u) = u, with Q = its covariance x `q_scale`;
     without an inertial estimate (vision-only; the concatenation variants, which have no separate
     inertial head; a window with no valid IMU sample) constant velocity, f(x) = x, with
     Q = diag(`cv_q_trans`^2 x 3, `cv_q_rot`^2 x 3); update g(x) = x against z with R as above.
   - omitted frames (`image_valid` = 0), and the frame right after one (no valid pair): predict only.
   The reported estimate is the filter's camera-0 relative pose and its covariance.

`requires=("imu",)` for the IMU variants; `proposed-vision-only` requires nothing and ignores the IMU.
This module imports no torch at import time (`viobench.baselines` must stay torch-free); torch loads when a
model is reset.
"""

from __future__ import annotations

import numpy as np
from viobench.baselines.learned import LEARNED_MODELS, find_weights, prepare_image, weights_provenance

from viobench.model_api import Estimate, SequenceInfo, register_model

PROPOSED_MODELS = {k: v[1] for k, v in LEARNED_MODELS.items() if v[0] == "proposed"}
_VAR_FLOOR = (1e-6, 1e-8)  # m^2, rad^2
# process="imu", chosen on the validation tails of 05 and 06 (docs/models/proposed.md, "Runtime filter"):
IMU_R_SCALE = 8.0  # the network's covariance x 8 (its errors are correlated from frame to frame)
IMU_ACC_NOISE = 0.5  # m/s^2/sqrt(s), 2.5 x ukf-vio's
IMU_GYRO_NOISE = 0.0015  # rad/s/sqrt(s), half ukf-vio's (with the time offset the gyro is that good)
# process="imu": the embedded IMU's lag behind the frames [s], the median over the training sequences of the
# shift that best aligns the gyro with the ground-truth rotation (scripts/imu_time_offset.py)
IMU_TIME_OFFSET = 0.055


class ProposedVio:
    """The proposed network + UKF. Config: `model` (registered name), `weights` (path; default the weights
    lookup), `mc_samples` (None: the trained config's), `process` ("imu" or "branch"; None: "imu" where
    the variant uses the IMU), `r_scale` (None: 8.0 for "imu", 1.0 for "branch"), `gate` (None), the IMU
    state's noise densities (`acc_noise` 0.5 m/s^2/sqrt(s), `gyro_noise` 0.0015 rad/s/sqrt(s), the others
    `ImuNoise`'s defaults) and its
    `imu_time_offset` (0.055 s: the IMU's lag behind the frames, `ImuStateFilter.time_offset`), for
    "branch" `q_scale` (1.0), `cv_q_trans` (0.5 m), `cv_q_rot` (0.02 rad); UKF `alpha` (1e-3), `beta` (2),
    `gamma` (1), `device` ("cpu"), `threads` (torch threads, default 1 so that parallel cells do not
    oversubscribe the cores; 0 leaves torch's setting), `train_seed` (None: the shipped or installed weights;
    K: the ablation's run of training seed K, `<model>.seed<K>.pt`), `zupt` (with "imu", also measure zero
    motion when the IMU window is stationary, `ImuStateFilter.zero_motion_update`; "branch" ignores it; on
    in the registry's defaults for the IMU variants, off when constructed directly), `scale_state` (with
    "imu", a 19th state: the log scale of the network's translation, `ImuStateFilter`'s `ScaleState`, prior
    std `scale_prior_std` 0.1 and walk `scale_walk` 0.003 per square root of a second; off: measured not to help, see
    docs/models/proposed.md), `epistemic_scale` (1.0: R = (aleatoric + k x epistemic variance) x r_scale)."""

    def __init__(self, model: str = "proposed", weights: str | None = None, mc_samples: int | None = None,
                 process: str | None = None, q_scale: float = 1.0, r_scale: float | None = None,
                 gate: float | None = None, cv_q_trans: float = 0.5, cv_q_rot: float = 0.02,
                 acc_noise: float = IMU_ACC_NOISE, gyro_noise: float = IMU_GYRO_NOISE,
                 acc_bias_walk: float = 1e-3,
                 gyro_bias_walk: float = 1e-5, gravity_walk: float = 0.01, dropout_q_scale: float = 25.0,
                 imu_time_offset: float = IMU_TIME_OFFSET, alpha: float = 1e-3, beta: float = 2.0,
                 gamma: float = 1.0, device: str = "cpu",
                 threads: int | None = 1, train_seed: int | None = None, zupt: bool = False,
                 scale_state: bool = False, scale_prior_std: float = 0.1, scale_walk: float = 0.003,
                 epistemic_scale: float = 1.0):
        from viobench.baselines.imu_state import ImuNoise, ScaleState

        if model not in PROPOSED_MODELS:
            raise ValueError(f"unknown proposed variant {model!r}; one of {sorted(PROPOSED_MODELS)}")
        if mc_samples is not None and int(mc_samples) < 1:
            raise ValueError("mc_samples must be >= 1")
        vision_only = PROPOSED_MODELS[model] == "vision_only"
        if process is None:
            process = "branch" if vision_only else "imu"
        if process not in ("imu", "branch"):
            raise ValueError(f"process must be 'imu' or 'branch', not {process!r}")
        if process == "imu" and vision_only:
            raise ValueError(f"{model} ignores the IMU, so its filter cannot be process='imu'; use 'branch'")
        # the zero-motion update pins the IMU state's velocity: the per-frame filter has none, so it ignores it
        self.process, self.zupt = process, bool(zupt) and process == "imu"
        self.scale = ScaleState(float(scale_prior_std), float(scale_walk)) if scale_state and process == "imu" else None
        self.imu_time_offset = float(imu_time_offset)
        self.gate = None if gate is None else float(gate)
        self.noise = ImuNoise(float(acc_noise), float(gyro_noise), float(acc_bias_walk), float(gyro_bias_walk),
                              float(gravity_walk), float(dropout_q_scale))
        self.model_name = model
        self.train_seed = None if train_seed is None else int(train_seed)
        self.weights_path = find_weights(model, weights, self.train_seed)  # raises, naming the training command
        self.mc_samples = None if mc_samples is None else int(mc_samples)
        if r_scale is None:
            r_scale = IMU_R_SCALE if process == "imu" else 1.0
        self.q_scale, self.r_scale = float(q_scale), float(r_scale)
        if not (np.isfinite(epistemic_scale) and epistemic_scale >= 0):
            raise ValueError(f"epistemic_scale must be a finite number >= 0, got {epistemic_scale!r}")
        self.epistemic_scale = float(epistemic_scale)
        self.cv_q = np.array([float(cv_q_trans) ** 2] * 3 + [float(cv_q_rot) ** 2] * 3)
        self.alpha, self.beta, self.gamma = float(alpha), float(beta), float(gamma)
        self.device, self.threads = device, threads
        self.net = None

    # ----------------------------------------------------------------- setup
    def _load(self) -> None:
        import torch
        from viobench.baselines.learned import load_weights

        if self.threads:
            torch.set_num_threads(int(self.threads))
        if self.net is None:
            self.net, self.meta = load_weights(self.weights_path, self.model_name, device=self.device)
            self.net.eval()
        self.cfg = self.net.config

    def reset(self, info: SequenceInfo, seed: int) -> None:
        import torch

        from viobench.ukf import SigmaPoints, UnscentedKalmanFilter
        from viobench.ukf_ops import RotationStateOps

        self._load()
        if self.cfg.uses_imu and not info.has_imu:
            raise ValueError(f"{self.model_name} needs IMU, which sequence {info.name} does not have")
        self.n = self.mc_samples or int(self.cfg.mc_samples)
        self.size = (int(self.cfg.image_width), int(self.cfg.image_height))
        torch.manual_seed(int(seed))  # dropout masks: reproducible per episode seed
        self.filter = self.ukf = None
        if self.process == "imu":
            from viobench.baselines.imu_state import ImuStateFilter, state_size
            from viobench.baselines.inertial import require_calibration

            try:
                frames = require_calibration(info, f"{self.model_name} (process='imu')")
            except ValueError as e:
                raise ValueError(f"{e}; or run it with --config process=branch (the per-frame filter, which needs "
                                 "no calibration)") from None
            points = SigmaPoints(state_size(self.scale), self.alpha, self.beta, self.gamma)
            self.filter = ImuStateFilter(frames, points, self.noise,
                                         self.model_name, time_offset=self.imu_time_offset, scale=self.scale)
        else:
            self.ops = RotationStateOps(6, rotvec_blocks=[3])
            self.points = SigmaPoints(6, self.alpha, self.beta, self.gamma)
            P0 = np.diag([1.0] * 3 + [0.01] * 3)
            self.ukf = UnscentedKalmanFilter(6, 6, self._fx, self._hx, self.points, np.zeros(6), P0,
                                             np.diag(self.cv_q), np.eye(6) * 1e-2, residual_x=self.ops.residual,
                                             mean_x=self.ops.mean, add_x=self.ops.add,
                                             residual_z=self.ops.residual, mean_z=self.ops.mean)
        self.prev: np.ndarray | None = None  # the previous frame, resized, or None when it was omitted
        self.started = False
        self.t_prev: float | None = None
        self.n_updates = self.n_predict_only = self.n_cv_predict = self.n_gated = 0
        self.last: dict = {}

    # ----------------------------------------------------------------- UKF models
    @staticmethod
    def _fx(x, u):
        return np.array(x if u is None else u, dtype=float)

    @staticmethod
    def _hx(x):
        return np.array(x, dtype=float)

    # ----------------------------------------------------------------- network
    def _summarise(self, t, r, s_t, s_r) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """N samples of (translation, Euler, s_t, s_r) -> mean pose (6,), variance (6,) = epistemic +
        aleatoric (floored), and the epistemic part alone (6,)."""
        from scipy.spatial.transform import Rotation
        from viobench.baselines.proposed_loss import euler_to_rotvec

        from viobench.ukf_ops import rotation_mean

        rv = euler_to_rotvec(r.double(), self.cfg.euler_seq).cpu().numpy()
        t = t.double().cpu().numpy()
        mt = t.mean(0)
        mr = rotation_mean(rv) if len(rv) > 1 else rv[0]
        dr = (Rotation.from_rotvec(mr).inv() * Rotation.from_rotvec(rv)).as_rotvec()  # tangent at the mean
        epi = np.r_[((t - mt) ** 2).mean(0), (dr ** 2).mean(0)] if len(t) > 1 else np.zeros(6)
        ale = np.r_[[float(np.exp(s_t.double().cpu().numpy()).mean()) / 3.0] * 3,
                    [float(np.exp(s_r.double().cpu().numpy()).mean()) / 3.0] * 3]
        var = epi + ale
        var[:3] = np.maximum(var[:3], _VAR_FLOOR[0])
        var[3:] = np.maximum(var[3:], _VAR_FLOOR[1])
        return np.r_[mt, mr], var, epi

    def _network(self, pair: np.ndarray | None, imu: np.ndarray, mask: np.ndarray, inertial_branch: bool = True):
        """(fused mean, var, epistemic var) or None, the same for the inertial branch or None (also when
        `inertial_branch` is False)."""
        import torch

        net, n = self.net, self.n
        imu_t = torch.from_numpy(np.asarray(imu, np.float32))[None]
        mask_t = torch.from_numpy(np.asarray(mask, np.float32))[None]
        with torch.no_grad():
            for m in net.modules():  # eval mode, dropout on (MC dropout)
                if isinstance(m, torch.nn.Dropout):
                    m.train()
            try:
                fused = inertial = None
                has_imu = inertial_branch and self.cfg.uses_imu and float(mask.sum()) > 0
                if pair is not None:
                    out = net(torch.from_numpy(pair)[None], imu_t, mask_t, repeat=n)
                    fused = self._summarise(out["translation"], out["rotation"], out["s_t"], out["s_r"])
                    if has_imu and out["branches"] is not None:
                        b = out["branches"]["imu"]
                        inertial = self._summarise(b["translation"], b["rotation"], b["s_t"], b["s_r"])
                elif has_imu and net.branch_heads is not None:
                    f = net.imu(imu_t.repeat_interleave(n, 0), mask_t.repeat_interleave(n, 0))
                    b = net.branch_heads["imu"](f)
                    inertial = self._summarise(b["translation"], b["rotation"], b["s_t"], b["s_r"])
            finally:
                net.eval()
        return fused, inertial

    def _R(self, est: tuple) -> np.ndarray:
        """The measurement covariance of a network estimate (mean, var, epistemic var): (var + (k - 1) x
        epistemic) x `r_scale`, k = `epistemic_scale`."""
        var = est[1] + (self.epistemic_scale - 1.0) * est[2]
        return np.diag(np.maximum(var, 1e-12) * self.r_scale)

    # ----------------------------------------------------------------- step
    def step(self, obs: dict) -> Estimate:
        valid = int(obs.get("image_valid", 1)) == 1
        img = prepare_image(obs["image"], self.size) if valid else None
        t = float(obs["t"])
        if not self.started:  # the episode's first frame: no motion to estimate
            self.started = True
            self.prev, self.t_prev = img, t
            return Estimate(np.zeros(6), np.eye(6) * 1e-6)
        t0, self.t_prev = self.t_prev, t
        pair = None if (img is None or self.prev is None) else np.stack([self.prev, img])
        self.prev = img
        if self.filter is not None:
            return self._step_imu(obs, pair, t0, t)
        fused, inertial = self._network(pair, obs["imu"], obs["imu_mask"])
        if inertial is not None:
            u, Q = inertial[0], np.diag(inertial[1] * self.q_scale)
        else:
            u, Q = None, np.diag(self.cv_q)
            self.n_cv_predict += 1
        self.ukf.predict(u, Q=Q)
        if fused is not None:
            self.ukf.update(fused[0], R=self._R(fused))
            self.n_updates += 1
        else:
            self.ukf.update(None)
            self.n_predict_only += 1
        self.last = {"fused": fused, "inertial": inertial}
        return Estimate(self.ukf.x.copy(), self.ukf.P.copy())

    def _step_imu(self, obs: dict, pair: np.ndarray | None, t0: float, t: float) -> Estimate:
        """process='imu': the IMU predicts the 18-d state, the fused network estimate updates it."""
        from viobench.ukf import UKFNumericalError

        f = self.filter
        fused = None if pair is None else self._network(pair, obs["imu"], obs["imu_mask"], inertial_branch=False)[0]
        try:
            f.predict(obs, t0, t)
            zp, Pz = f.output()
            if fused is None:
                f.skip()
                self.n_predict_only += 1
            else:
                R = self._R(fused)
                if self.gate is not None and f.mahalanobis2(fused[0], R, *f.output(measured=True)) > self.gate:
                    f.skip()
                    self.n_gated += 1
                else:
                    f.update(fused[0], R)
                    self.n_updates += 1
                    zp, Pz = f.output()
            if self.zupt and f.zero_motion_update():
                zp, Pz = f.output()
        except UKFNumericalError as e:
            raise RuntimeError(f"UKF numerical failure at frame {int(obs['index'])} ({e})") from e
        self.last = {"fused": fused, "inertial": None}
        return Estimate(zp, Pz)

    def diagnostics(self) -> dict:
        """What the filter did in this episode (stored in the record's `diagnostics`)."""
        d = {"filter": self.process, "mc_samples": self.n, "updates": self.n_updates,
             "predict_only": self.n_predict_only, "gated": self.n_gated, **weights_provenance(self.meta)}
        if self.filter is not None:
            d["imu_windows_empty"] = self.filter.n_no_imu
            if self.zupt:
                d["zero_motion_updates"] = self.filter.n_zero_motion
            if self.scale is not None:
                from viobench.baselines.imu_state import S

                d["scale_final"] = float(np.exp(self.filter.ukf.x[S]))  # the measured translation / the state's
        else:
            d["constant_velocity_predictions"] = self.n_cv_predict
        return d


def _factory(name: str):
    def make(**cfg) -> ProposedVio:
        return ProposedVio(model=name, **cfg)

    make.__name__ = f"make_{name.replace('-', '_')}"
    return make


_DESCRIPTIONS = {
    "proposed": "Proposed: multiscale CNN + IMU ViT, uncertainty-guided gate fusion, uncertainty loss, MC dropout + UKF",
    "proposed-standard-fusion": "Proposed ablation: concatenated features, MSE loss (+ UKF)",
    "proposed-adaptive-fusion": "Proposed ablation: gate fusion, MSE loss (+ UKF)",
    "proposed-uncertainty-loss": "Proposed ablation: concatenated features, uncertainty loss (+ UKF)",
    "proposed-vision-only": "Proposed ablation: visual branch only, uncertainty loss, constant-velocity UKF",
}

# the IMU variants' filter, in the registry's defaults: part of every cell's identity, so records of an earlier
# filter (the first release's per-frame one, config {}; the untimed IMU state, {"process": "imu"}; the IMU state
# without the zero-motion update, no "zupt" key) never match
# (r_scale stays out: its default depends on `process`)
FILTER_DEFAULTS = {"process": "imu", "imu_time_offset": IMU_TIME_OFFSET, "acc_noise": IMU_ACC_NOISE,
                   "gyro_noise": IMU_GYRO_NOISE, "zupt": True}
for _name, _variant in PROPOSED_MODELS.items():
    register_model(_name, requires=() if _variant == "vision_only" else ("imu",),
                   description=_DESCRIPTIONS[_name],
                   **({} if _variant == "vision_only" else FILTER_DEFAULTS))(_factory(_name))
