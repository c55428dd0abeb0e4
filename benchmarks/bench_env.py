"""Replay-env speed: env steps/s at native resolution for `none`, each corruption at --severity, `all` and each
scenario, on one core; beside them, the time of `imagecorruptions`' own definition of the same operation.

Usage: python benchmarks/bench_env.py [--sequence 04] [--root R] [--frames 200] [--repeats 3] [--synthetic]
       [--severity 3] [--corruptions a,b:key=value] [--paper-only] [--default-malloc]
Reads the embedded sequence from the decoded cache (prepared first if missing); --synthetic replays an
in-memory synthetic sequence of native size (1226x370) instead, to time the env without the data layer.
Each figure is the best of --repeats passes over the first --frames frames (reset excluded). The allocator is
set as in `viobench run` (`viobench.malloc.keep_freed_memory`); --default-malloc leaves glibc's defaults.

The last column times `imagecorruptions` (ImageNet-C's reference package; `pip install --no-deps
imagecorruptions`, as .ci/run does) on the same frame stacked to RGB, as its `corrupt` takes it: gaussian_noise,
shot_noise (beside our low_light), brightness (beside our `exposure`, which at ev 0 and an offset is the same
operation) and jpeg_compression, at its severity 3. Without the package, the column times its definitions
written out with the libraries it calls (float64 numpy noise, scikit-image's HSV round trip, PIL's JPEG) and
says so. Run in the same process, so the ratio is fair on a noisy machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine, one_core  # noqa: E402

one_core()

import numpy as np  # noqa: E402

from viobench.corruptions import ALL_ORDER, corruptions_by_family, list_scenarios  # noqa: E402
from viobench.env import make_kitti_env  # noqa: E402


def _sequence(args):
    if args.synthetic:
        sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
        from synthetic import make_sequence

        return make_sequence(max(args.frames, 2), size=(1226, 370), name=args.sequence)
    from viobench.data import open_sequence

    return open_sequence(args.sequence, root=args.root)


def _reference_ops() -> tuple[str, dict]:
    """imagecorruptions' operations that we share with it, name -> f(gray uint8 image), and their source."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
    from imagenet_c import import_imagecorruptions

    ic = import_imagecorruptions()
    if ic is not None:
        def package(name):
            return lambda x: ic.corrupt(np.dstack([x] * 3), severity=3, corruption_name=name)

        from importlib.metadata import version

        return f"imagecorruptions {version('imagecorruptions')}", {
            "gaussian_noise": package("gaussian_noise"), "low_light": package("shot_noise"),
            "exposure": package("brightness"), "jpeg": package("jpeg_compression")}
    import io

    def gaussian_noise(x, c=0.18):  # its severity 3
        x = np.array(np.dstack([x] * 3)) / 255.0
        return np.clip(x + np.random.normal(size=x.shape, scale=c), 0, 1) * 255

    def brightness(x, c=0.3):  # its severity 3
        from skimage import color

        x = color.rgb2hsv(np.array(np.dstack([x] * 3)) / 255.0)
        x[:, :, 2] = np.clip(x[:, :, 2] + c, 0, 1)
        return np.clip(color.hsv2rgb(x), 0, 1) * 255

    def jpeg(x, q=15):  # its severity 3
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(np.dstack([x] * 3)).save(buf, "JPEG", quality=q)
        return np.asarray(Image.open(buf))

    return "its formulas (imagecorruptions is not installed)", {
        "gaussian_noise": gaussian_noise, "exposure": brightness, "jpeg": jpeg}


def time_reference(op, image: np.ndarray, repeats: int = 20) -> float:
    """Best ms of `op` on `image` over `repeats` calls."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        op(image)
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def _spec(text: str) -> tuple[str, dict | None]:
    """'fog:depth=stereo' -> ('fog', {'fog': {'depth': 'stereo'}}): a corruption with parameter overrides."""
    name, _, rest = text.partition(":")
    if not rest:
        return name, None
    kv = dict(item.split("=", 1) for item in rest.split(";"))
    return name, {name: {k: (float(v) if v.replace(".", "", 1).isdigit() else v) for k, v in kv.items()}}


def bench(seq, corruption: str, frames: int, repeats: int, stereo: bool, severity=None) -> tuple[float, float]:
    name, params = _spec(corruption)
    env = make_kitti_env(seq, corruption=name, seed=0, stereo=stereo, severity=severity, corruption_params=params)
    action = {"pose": np.zeros(6)}
    best, reset_s = 0.0, float("inf")
    stop = min(len(seq), frames)
    for k in range(stop):  # warm-up: page in the cached frames before timing
        seq.image(k, 0)
    for _ in range(repeats):
        t0 = time.perf_counter()
        env.reset(seed=0, options={"start": 0, "stop": stop})
        reset_s = min(reset_s, time.perf_counter() - t0)
        t0 = time.perf_counter()
        n = 0
        terminated = False
        while not terminated:
            _, _, terminated, _, _ = env.step(action)
            n += 1
        best = max(best, n / (time.perf_counter() - t0))
    return best, reset_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", default="04")
    ap.add_argument("--root", default=None)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--stereo", action="store_true")
    ap.add_argument("--synthetic", action="store_true")
    ap.add_argument("--severity", type=int, default=3, help="the level of each corruption (default 3)")
    ap.add_argument("--corruptions", default=None, help="comma-separated (default: every corruption, all, scenarios)")
    ap.add_argument("--paper-only", action="store_true", help="only none, the paper's six and all")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc's allocator at its defaults (viobench's processes keep freed buffers)")
    args = ap.parse_args()
    if not args.default_malloc:
        from viobench.malloc import keep_freed_memory

        keep_freed_memory()  # as `viobench run` and its workers do
    seq = _sequence(args)
    print(f"machine: {machine()}; allocator: {'glibc defaults' if args.default_malloc else 'freed buffers kept'}")
    src = "synthetic in-memory" if args.synthetic else f"{seq.source.kind} ({seq.source.root})"
    print(f"sequence {seq.name}: {len(seq)} frames, {seq.image_size[0]}x{seq.image_size[1]}, {src}, "
          f"{'stereo' if args.stereo else 'left only'}, first {min(len(seq), args.frames)} frames")
    for _ in range(3):  # warm-up: allocator, page cache and the CPU's clock (the first rows ran slow without it)
        bench(seq, "none", args.frames, 1, args.stereo)
        bench(seq, "blur", args.frames, 1, args.stereo)
    if args.corruptions:
        names = [c for c in args.corruptions.split(",") if c]
    elif args.paper_only:
        names = ["none", *ALL_ORDER, "all"]
    else:
        names = ["none", *[n for ns in corruptions_by_family().values() for n in ns], "all", *list_scenarios()]
        names.insert(names.index("fog") + 1, "fog:depth=stereo")
        names.insert(names.index("fog") + 2, "fog:depth=ground")
    ref_source, refs = _reference_ops()
    frame = np.ascontiguousarray(seq.image(0, 0))
    print(f"level {args.severity} (scenarios: their own levels); imagecorruptions_ms: {ref_source}, its severity 3")
    print(f"{'corruption':<24} {'steps/s':>8} {'ms/step':>8} {'reset_ms':>9} {'imagecorruptions_ms':>20}")
    for c in names:
        sps, reset_s = bench(seq, c, args.frames, args.repeats, args.stereo, args.severity)
        ref = f"{time_reference(refs[c], frame):>20.2f}" if c in refs else f"{'':>20}"  # same process, same core
        print(f"{c:<24} {sps:>8.0f} {1e3 / sps:>8.2f} {reset_s * 1e3:>9.1f} {ref}")


if __name__ == "__main__":
    main()
