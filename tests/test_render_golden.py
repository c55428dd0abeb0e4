"""Pinned checksums of rendered frames: the cache's RENDER_VERSION must change whenever the pixels do."""

import hashlib

import numpy as np
import pytest

from viobench.data import cache
from viobench.data.render import RENDER_VERSION

# sha256 (first 16 hex digits) of frames rendered at RENDER_VERSION "3199fbd125a62f5b"
# (sequence, frame) -> (left, right)
GOLDEN = {
    ("04", 0): ("2ebd537e55e6bdd9", "1e51e3ac3590c147"),
    ("04", 270): ("be373f429258dc07", "74611a4bc29cd700"),
    ("07", 500): ("9f40f351d1d42fdb", "01da8962a7578bc1"),
}


def _digest(img: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(img).tobytes()).hexdigest()[:16]


@pytest.mark.parametrize("name,k", sorted(GOLDEN))
def test_rendered_frames_match_their_version(name, k):
    assert RENDER_VERSION == "3199fbd125a62f5b", "new version: re-pin GOLDEN with frames of the new renderer"
    state = cache._worker_renderer(name)
    _, _, P1 = cache._pose_and_calib(name)
    right = np.eye(4)
    right[0, 3] = -P1[0, 3] / P1[0, 0]
    got = (_digest(state["renderer"].render(state["poses"][k])),
           _digest(state["renderer"].render(state["poses"][k] @ right)))
    assert got == GOLDEN[name, k], (
        f"frame {k} of {name} changed: bump RENDER_VERSION in viobench/data/render.py and re-pin GOLDEN")


def test_cache_carries_the_render_version():
    assert cache._renderer_version() == RENDER_VERSION
