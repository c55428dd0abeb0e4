"""Write the sample frames in docs/images/ exactly as the embedded cache renders them.

Run from the repository root: `python scripts/sample_frames.py`.
"""

from __future__ import annotations

import cv2

from viobench.data import cache
from viobench.data.render import Renderer
from viobench.data.world import build_world

SAMPLES = [("04", 100), ("00", 250)]


def main() -> None:
    for name, k in SAMPLES:
        poses, P0, P1 = cache._pose_and_calib(name)
        w, h = cache.IMAGE_SIZE[name]
        ren = Renderer(build_world(poses, cache.WORLD_SEED + int(name)), P0[:, :3], w, h)
        right = poses[k].copy()
        right[:3, 3] += poses[k][:3, 0] * (-P1[0, 3] / P1[0, 0])  # camera 1 at +baseline along camera 0's x
        for cam, pose in (("left", poses[k]), ("right", right)):
            path = f"docs/images/render_{name}_{k:06d}_{cam}.png"
            cv2.imwrite(path, ren.render(pose))
            print("wrote", path)


if __name__ == "__main__":
    main()
