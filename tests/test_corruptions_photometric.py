"""Photometric corruptions: gaussian_noise, low_light, exposure, exposure_flicker, jpeg.

Oracles on real KITTI frames (tests/data/kitti_mini, sequence 06): the noise std and the Poissonian-Gaussian
variance law per gray level, the recovered flicker gain, agreement with ImageNet-C's definitions (written out
here with the libraries `imagecorruptions` uses: numpy, scikit-image, PIL), and with the package itself
(`tests/imagenet_c.py`; skipped where it is not installed).
"""

from __future__ import annotations

import dataclasses
import functools
import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.stats import chi2_contingency, chisquare

import viobench.corruptions as vc
from viobench.corruptions import photometric as ph
from viobench.data.odometry import load_sequence
from viobench.env import make_kitti_env
from imagenet_c import import_imagecorruptions
from synthetic import make_sequence, play as _frames

MINI = Path(__file__).parent / "data" / "kitti_mini"
NAMES = ["gaussian_noise", "low_light", "exposure", "exposure_flicker", "jpeg"]
RANDOM = ["gaussian_noise", "low_light", "exposure_flicker"]
# ImageNet-C's ladders (Hendrycks & Dietterich 2019; imagecorruptions 1.1.2), severities 1..5
INC_GAUSSIAN = [0.08, 0.12, 0.18, 0.26, 0.38]
INC_SHOT = [60, 25, 12, 5, 3]
INC_BRIGHTNESS = [0.1, 0.2, 0.3, 0.4, 0.5]
INC_JPEG = [25, 18, 15, 10, 7]
# Measured on kitti_mini 06, frames 0, 10, .., 50, at every ImageNet-C quality: OpenCV and PIL give identical
# JPEG round trips (max 0, mean 0 gray levels). Allowed: another libjpeg build may round the DCT differently.
JPEG_MAX_ABS, JPEG_MEAN_ABS = 2, 0.05


@pytest.fixture(scope="module")
def real():
    """kitti_mini 06 (51 real 1226x370 frames, left camera), decoded once."""
    seq = load_sequence(MINI, "06")
    return dataclasses.replace(seq, _load_image=functools.lru_cache(maxsize=None)(seq._load_image))


@pytest.fixture(scope="module")
def frames(real):
    return [real.image(k) for k in range(0, 51, 10)]


@pytest.fixture(scope="module")
def seq():
    return make_sequence(30, size=(320, 192))


class _Env:
    """The two attributes an ImageCorruption reads, for calling one directly on a real frame."""

    image_keys = ("image",)
    episode_seed, seq_id = 0, 6


def _apply(name: str, image: np.ndarray, k: int = 0, seed: int = 0, severity=3, **params) -> tuple[np.ndarray, dict]:
    """Corruption `name` applied to one image as frame k of episode seed `seed`: (image, record)."""
    corr = vc.get_corruption(name).cls(vc.make_config(name, severity, **params))
    env = _Env()
    env.episode_seed = seed
    obs = {"image": image.copy(), "image_valid": np.int64(1)}
    record = corr.frame(obs, k, env)
    return obs["image"], record


def _by_level(x: np.ndarray, y: np.ndarray):
    """Per input gray level: the count, mean and variance of y (float arrays of 256)."""
    x, y = x.reshape(-1), y.reshape(-1).astype(np.float64)
    n = np.bincount(x, minlength=256).astype(np.float64)
    s1 = np.bincount(x, y, minlength=256)
    s2 = np.bincount(x, y * y, minlength=256)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / n
        var = (s2 - n * mean ** 2) / (n - 1)
    return n, mean, var


# ------------------------------------------------------------------ registry, ladders, validation
def test_registered_with_physical_ladders_and_sources():
    table = {"gaussian_noise": ("sigma", INC_GAUSSIAN), "low_light": ("photons", [1000, 300, 100, 30, 10]),
             "exposure": ("ev", [0.25, 0.5, 0.75, 1, 1.5]), "exposure_flicker": ("sigma_ev", [0.05, 0.1, 0.2, 0.3, 0.5]),
             "jpeg": ("quality", INC_JPEG)}
    by_family = vc.corruptions_by_family()
    for name, (key, ladder) in table.items():
        spec = vc.get_corruption(name)
        assert spec.family == "image" and name in by_family["image"] and spec.source and spec.doc
        assert [spec.levels[s][key] for s in vc.SEVERITIES] == ladder
        assert vc.make_config(name).severity == 3
    assert all(vc.severity_table("low_light")[s]["read_noise"] == 2.0 for s in vc.SEVERITIES)
    for name, bad in (("gaussian_noise", {"sigma": -0.1}), ("gaussian_noise", {"method": "fast"}),
                      ("low_light", {"photons": 0.0}), ("low_light", {"read_noise": -1.0}),
                      ("exposure", {"offset": 1.5}), ("exposure_flicker", {"sigma_ev": -0.1}),
                      ("jpeg", {"quality": 0}), ("jpeg", {"quality": 101}), ("jpeg", {"quality": 15.5})):
        with pytest.raises(ValueError):
            vc.make_config(name, **bad)


# ------------------------------------------------------------------ the exact per-level sampler
@pytest.mark.parametrize("pmf", [lambda: ph.gaussian_pmf(0.18 * 255), lambda: ph.poisson_gaussian_pmf(10.0, 2.0),
                                 lambda: ph.poisson_gaussian_pmf(1000.0, 0.0)])
def test_alias_table_holds_the_distribution_to_2e_24(pmf):
    P = pmf()
    np.testing.assert_allclose(P.sum(axis=1), 1.0, atol=1e-12)
    e = ph.alias_table(P).reshape(256, 256).astype(np.int64)
    t, b, a = e >> 16, (e >> 8) & 255, e & 255
    Q = np.zeros((256, 256))
    for v in range(256):
        np.add.at(Q[v], a[v], t[v] / 2.0**24)
        np.add.at(Q[v], b[v], (2**16 - t[v]) / 2.0**24)
    assert np.abs(Q - P).max() <= 2.0**-24


def test_sampler_draws_the_table_distribution():
    P = ph.poisson_gaussian_pmf(30.0, 2.0)
    table = ph.alias_table(P)
    rng = np.random.default_rng(1)
    for v in (0, 40, 128, 250):
        out = ph.sample_levels(np.full((301, 1001), v, np.uint8), table, rng)  # odd sizes
        counts = np.bincount(out.reshape(-1), minlength=256).astype(float)
        expected = P[v] * out.size
        keep = expected >= 20
        obs = np.append(counts[keep], counts[~keep].sum())
        exp = np.append(expected[keep], expected[~keep].sum())
        assert chisquare(obs[exp > 0], exp[exp > 0] * obs.sum() / exp[exp > 0].sum()).pvalue > 1e-4


# ------------------------------------------------------------------ gaussian_noise
def test_gaussian_noise_std_on_real_frames(frames):
    """The residual std is sigma (plus 1/12 DN^2 of rounding) at every gray level 5 sigma from both clips:
    level 1 (20.4 DN: levels 102..153) and a 0.05 override (12.75 DN: levels 64..191)."""
    for sev, params in ((1, {}), (3, {"sigma": 0.05})):
        sigma_dn = vc.make_config("gaussian_noise", sev, **params).p["sigma"] * 255
        lo, hi = int(np.ceil(5 * sigma_dn)), int(255 - 5 * sigma_dn)
        res = []
        for k, f in enumerate(frames):
            out, _ = _apply("gaussian_noise", f, k=k, severity=sev, **params)
            keep = (f >= lo) & (f <= hi)
            res.append(out[keep].astype(float) - f[keep])
        res = np.concatenate(res)
        assert res.size > 100_000
        assert abs(res.mean()) < 5 * sigma_dn / np.sqrt(res.size)
        assert abs(res.std() / np.sqrt(sigma_dn ** 2 + 1 / 12) - 1) < 0.01


@pytest.mark.parametrize("method", ["table", "direct"])
def test_gaussian_noise_agrees_with_imagenet_c_definition(frames, method):
    """Every level, clipping included: per-gray-level mean and variance of the output equal those of ImageNet-C's
    clip(x/255 + N(0, c), 0, 1) * 255 (numpy, rounded to integers as ours) within 5 standard errors."""
    f = frames[1]
    rng = np.random.default_rng(7)
    for sev, c in enumerate(INC_GAUSSIAN, start=1):
        ours = np.concatenate([_apply("gaussian_noise", f, k=k, severity=sev, method=method)[0] for k in range(4)])
        x = np.concatenate([f] * 4)
        ref = np.rint(np.clip(x / 255.0 + rng.normal(size=x.shape, scale=c), 0, 1) * 255)
        n, m1, v1 = _by_level(x, ours)
        _, m2, v2 = _by_level(x, ref)
        ok = n >= 500
        n, m1, m2, v1, v2 = n[ok], m1[ok], m2[ok], v1[ok], v2[ok]
        assert np.all(np.abs(m1 - m2) <= 5 * np.sqrt((v1 + v2) / n) + 1e-9)
        se_var = (v1 + v2) / np.sqrt(n) * 1.5  # two sample variances; 1.5: clipped outputs are not Gaussian
        assert np.all(np.abs(v1 - v2) <= 5 * se_var + 1e-9)


def _imagecorruptions():
    """The `imagecorruptions` package, or a skip when it is not installed."""
    ic = import_imagecorruptions()
    if ic is None:
        pytest.skip("imagecorruptions is not installed (.ci/run: pip install --no-deps imagecorruptions)")
    return ic


def test_gaussian_noise_against_imagecorruptions(frames):
    ic = _imagecorruptions()
    f = frames[2]
    np.random.seed(0)
    theirs = ic.corrupt(f, severity=3, corruption_name="gaussian_noise")[..., 0]  # np.uint8: truncated
    ours, _ = _apply("gaussian_noise", f, severity=3)
    mid = (f >= 100) & (f <= 155)
    d_theirs, d_ours = theirs[mid].astype(float) - f[mid], ours[mid].astype(float) - f[mid]
    assert abs(d_ours.std() / d_theirs.std() - 1) < 0.02
    assert abs((d_ours.mean() - d_theirs.mean()) - 0.5) < 0.3  # their uint8 cast truncates: 0.5 DN lower


# ------------------------------------------------------------------ low_light
@pytest.mark.parametrize("severity", [1, 3])
def test_low_light_variance_law_on_a_real_frame(frames, severity):
    """var_DN = g^2 (lambda + read^2) + 1/12 and mean_DN = x per gray level, lambda = x/255 photons, g = 255/photons,
    over 8 seeds of one real frame, at every level whose output is unclipped (mean +- 5 sd inside 0..255)."""
    f = frames[3]
    cfg = vc.make_config("low_light", severity)
    photons, read = cfg.p["photons"], cfg.p["read_noise"]
    g = 255.0 / photons
    out = np.concatenate([_apply("low_light", f, seed=s, severity=severity)[0] for s in range(8)])
    n, mean, var = _by_level(np.concatenate([f] * 8), out)
    v = np.arange(256)
    law = g * g * (v / 255.0 * photons + read * read) + 1 / 12
    sd = np.sqrt(law)
    ok = (n >= 2000) & (v - 5 * sd > 0) & (v + 5 * sd < 255)
    assert ok.sum() > 40
    n, mean, var, law, v = n[ok], mean[ok], var[ok], law[ok], v[ok]
    assert np.all(np.abs(mean - v) <= 5 * np.sqrt(law / n))
    assert np.all(np.abs(var / law - 1) <= 5 * np.sqrt(2.0 / n) * 1.2)
    (slope, intercept), cov = np.polyfit(v, var, 1, w=np.sqrt(n / 2) / law, cov="unscaled")
    se_slope, se_intercept = np.sqrt(np.diag(cov))
    assert abs(slope - g) < 5 * se_slope  # g^2 * photons / 255 = g DN^2 per gray level
    assert abs(intercept - (g * g * read * read + 1 / 12)) < 5 * se_intercept
    print(f"level {severity}: slope {slope:.4f} (g {g:.4f}, se {se_slope:.4f}), intercept {intercept:.3f} "
          f"(g^2 r^2 + 1/12 = {g * g * read * read + 1 / 12:.3f}, se {se_intercept:.3f}), {v.size} levels")


def test_low_light_is_exact_poisson_at_few_photons(frames):
    """Level 5 (10 e- at full scale, 25.5 DN per electron): at each of the 8 most common gray levels the
    output histogram matches that of numpy's exact Poisson sampler (method direct; two-sample chi-square)."""
    f = frames[4]
    x = np.concatenate([f] * 4).reshape(-1)
    tab = np.concatenate([_apply("low_light", f, seed=s, severity=5)[0] for s in range(4)]).reshape(-1)
    dire = np.concatenate([_apply("low_light", f, seed=s, severity=5, method="direct")[0]
                           for s in range(4)]).reshape(-1)
    for lvl in np.argsort(np.bincount(x, minlength=256))[-8:]:
        h = np.stack([np.bincount(tab[x == lvl], minlength=256), np.bincount(dire[x == lvl], minlength=256)])
        h = h[:, h.sum(axis=0) >= 10]
        assert chi2_contingency(h).pvalue > 1e-4


def test_low_light_agrees_with_imagenet_c_shot_noise(frames):
    """With no read noise, low_light at photons = c is ImageNet-C's shot_noise at c:
    clip(Poisson(x/255 c) / c, 0, 1) * 255 (numpy, rounded as ours): per-level mean and variance agree."""
    f = frames[5]
    rng = np.random.default_rng(3)
    x = np.concatenate([f] * 3)
    for c in INC_SHOT:
        ours = np.concatenate([_apply("low_light", f, k=k, photons=float(c), read_noise=0.0)[0] for k in range(3)])
        ref = np.rint(np.clip(rng.poisson(x / 255.0 * c) / c, 0, 1) * 255)
        n, m1, v1 = _by_level(x, ours)
        _, m2, v2 = _by_level(x, ref)
        ok = n >= 2000
        n, m1, m2, v1, v2 = n[ok], m1[ok], m2[ok], v1[ok], v2[ok]
        assert np.all(np.abs(m1 - m2) <= 5 * np.sqrt((v1 + v2) / n) + 1e-9)
        assert np.all(np.abs(v1 - v2) <= 5 * (v1 + v2) / np.sqrt(n) * 1.5 + 1e-9)


def test_low_light_against_imagecorruptions_shot_noise(frames):
    ic = _imagecorruptions()
    f = frames[1]
    np.random.seed(0)
    theirs = ic.corrupt(f, severity=1, corruption_name="shot_noise")[..., 0].astype(float)  # c = 60, truncated
    ours, _ = _apply("low_light", f, photons=60.0, read_noise=0.0)
    mid = (f >= 60) & (f <= 120)
    d_theirs, d_ours = theirs[mid] - f[mid], ours[mid].astype(float) - f[mid]
    assert abs(d_ours.std() / d_theirs.std() - 1) < 0.03


def test_low_light_records_its_physics(seq):
    env = make_kitti_env(seq, corruption="low_light", severity=3)
    _, info = env.reset()
    ep = info["corruptions"][0]["episode"]
    assert ep["gain_dn_per_e"] == pytest.approx(2.55)
    assert ep["snr_full_scale"] == pytest.approx(100 / np.sqrt(104))
    assert ep["ev_below_full_well"] == pytest.approx(np.log2(10700 / 100))


# ------------------------------------------------------------------ exposure
def test_exposure_is_gain_and_clipping(frames):
    for ev in (0.5, 1.0, 3.0, -1.0, -2.5):
        out, _ = _apply("exposure", frames[0], ev=ev)
        assert np.array_equal(out, np.clip(np.rint(frames[0] * 2.0 ** ev), 0, 255).astype(np.uint8))
    out, _ = _apply("exposure", frames[0], severity=4)
    assert out[frames[0] >= 128].min() == 255  # +1 EV (level 4) saturates the top half of the scale


def test_exposure_offset_equals_imagenet_c_brightness(frames):
    """ev = 0, offset = c is ImageNet-C's brightness at c (scikit-image rgb2hsv, V += c, clip, hsv2rgb) on a
    gray frame: within 0.5 gray level of its float output, within 1 of its uint8 (truncating) output.
    Half the rows of a real frame plus a ramp through all 256 levels."""
    from skimage.color import hsv2rgb, rgb2hsv

    f = np.vstack([frames[0][::2], np.resize(np.arange(256, dtype=np.uint8), (2, frames[0].shape[1]))])
    hsv0 = rgb2hsv(np.stack([f] * 3, axis=-1) / 255.0)
    for c in INC_BRIGHTNESS:
        hsv = hsv0.copy()
        hsv[..., 2] = np.clip(hsv[..., 2] + c, 0, 1)
        ref = np.clip(hsv2rgb(hsv), 0, 1) * 255
        assert np.abs(ref[..., 0] - ref[..., 2]).max() < 1e-9  # gray stays gray
        ours, _ = _apply("exposure", f, ev=0.0, offset=c)
        assert np.abs(ours - ref[..., 0]).max() <= 0.5 + 1e-9
        assert np.abs(ours.astype(int) - np.uint8(ref[..., 0])).max() <= 1


def test_exposure_against_imagecorruptions_brightness(frames):
    ic = _imagecorruptions()
    for sev, c in enumerate(INC_BRIGHTNESS, start=1):
        theirs = ic.corrupt(frames[0], severity=sev, corruption_name="brightness")
        ours, _ = _apply("exposure", frames[0], ev=0.0, offset=c)
        assert np.abs(ours.astype(int) - theirs[..., 0]).max() <= 1


# ------------------------------------------------------------------ exposure_flicker
def _log2_gain(clean: np.ndarray, out: np.ndarray) -> float:
    """The frame's gain recovered from the images: median ratio over mid-range, unclipped pixels."""
    keep = (clean >= 40) & (clean <= 200) & (out < 255) & (out > 0)
    return float(np.log2(np.median(out[keep] / clean[keep].astype(float))))


def test_exposure_flicker_gain_std_on_real_frames(real):
    """Level 3 (0.2 EV) over 51 real frames x 3 seeds: the recovered log2 gain is the recorded one and has the
    declared std (153 frames: 3.5 standard errors of a std estimate is 20 %)."""
    clean = [real.image(k) for k in range(len(real))]
    env = make_kitti_env(real, corruption="exposure_flicker")
    got, recorded = [], []
    for seed in range(3):
        obs, infos = _frames(env, seed=seed)
        for k, (o, info) in enumerate(zip(obs, infos)):
            rec = info["corruption_frame"]["exposure_flicker"]
            got.append(_log2_gain(clean[k], o["image"]))
            recorded.append(rec["ev"])
            assert rec["gain"] == pytest.approx(2.0 ** rec["ev"]) and rec["ev"] == pytest.approx(0.2 * rec["n"])
    got, recorded = np.array(got), np.array(recorded)
    assert np.abs(got - recorded).max() < 0.01
    assert abs(got.std(ddof=1) / 0.2 - 1) < 0.2


def test_exposure_flicker_draws_are_standard_normal_and_shared_by_both_cameras():
    tiny = make_sequence(2000, size=(48, 32))
    env = make_kitti_env(tiny, corruption="exposure_flicker", stereo=True)
    obs, infos = _frames(env, seed=4)
    n = np.array([i["corruption_frame"]["exposure_flicker"]["n"] for i in infos])
    assert abs(n.mean()) < 4 / np.sqrt(n.size) and abs(n.std() - 1) < 4 / np.sqrt(2 * n.size)
    for k in (0, 7, 1999):
        gain = infos[k]["corruption_frame"]["exposure_flicker"]["gain"]
        for key in ("image", "image_right"):
            clean = tiny.image(k, 0 if key == "image" else 1)
            assert np.array_equal(obs[k][key], np.clip(np.rint(clean * gain), 0, 255).astype(np.uint8))


# ------------------------------------------------------------------ jpeg
def _pil_jpeg(image: np.ndarray, quality: int, rgb: bool = False) -> np.ndarray:
    """PIL's JPEG round trip, as imagecorruptions' jpeg_compression (rgb: the gray frame stacked to RGB first)."""
    buf = io.BytesIO()
    pil = Image.fromarray(np.stack([image] * 3, axis=-1) if rgb else image)
    pil.save(buf, "JPEG", quality=quality)
    buf.seek(0)
    out = np.asarray(Image.open(buf))
    return out[..., 0] if rgb else out


def test_jpeg_equals_pil_round_trip(frames):
    for f in frames[::2]:
        for sev, q in enumerate(INC_JPEG, start=1):
            ours, rec = _apply("jpeg", f, severity=sev)
            assert 0 < rec["bytes"] < f.size / 4
            for rgb in (False, True):
                err = np.abs(ours.astype(int) - _pil_jpeg(f, q, rgb))
                assert err.max() <= JPEG_MAX_ABS and err.mean() <= JPEG_MEAN_ABS
    lo, _ = _apply("jpeg", frames[0], severity=1)
    hi, _ = _apply("jpeg", frames[0], severity=5)
    assert np.abs(hi.astype(int) - frames[0]).mean() > np.abs(lo.astype(int) - frames[0]).mean() + 1


def test_jpeg_against_imagecorruptions(frames):
    ic = _imagecorruptions()
    for sev in (1, 3, 5):
        theirs = ic.corrupt(frames[0], severity=sev, corruption_name="jpeg_compression")
        ours, _ = _apply("jpeg", frames[0], severity=sev)
        err = np.abs(ours.astype(int) - np.asarray(theirs)[..., 0])
        assert err.max() <= JPEG_MAX_ABS and err.mean() <= JPEG_MEAN_ABS


# ------------------------------------------------------------------ seeding, env checks
@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_bytes_across_slices_different_seed_different(seq, name):
    env = make_kitti_env(seq, corruption=name, stereo=True)
    full, _ = _frames(env, seed=5)
    part, _ = _frames(env, seed=5, options={"start": 5})
    for a, b in zip(full[5:], part):
        for key in ("image", "image_right"):
            assert np.array_equal(a[key], b[key])
    other, _ = _frames(env, seed=6, options={"start": 5, "stop": 8})
    same = all(np.array_equal(a["image"], b["image"]) for a, b in zip(full[5:8], other))
    assert same == (name not in RANDOM)  # exposure and jpeg draw nothing
    clean, _ = _frames(make_kitti_env(seq, stereo=True), options={"start": 5, "stop": 8})
    assert not any(np.array_equal(a["image"], c["image"]) for a, c in zip(other, clean))


