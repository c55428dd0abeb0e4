"""`imagecorruptions` (ImageNet-C's reference package), the oracle of the tests and the benchmark that compare
with it: imported where installed, None where not (it is a test-only dependency; .ci/run installs it)."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path


def import_imagecorruptions():
    """The package, or None when it is not installed.

    Its 1.1.2 (the last release) imports `pkg_resources`, which setuptools >= 82 no longer ships, for
    `resource_filename` (the frost textures, which nothing here uses). Where it is missing, a stand-in
    holding only that function is in `sys.modules` during the import and removed after it; the corruptions
    compared here use numpy, scikit-image and PIL, never it.
    """
    if "imagecorruptions" in sys.modules:
        return sys.modules["imagecorruptions"]
    if importlib.util.find_spec("imagecorruptions") is None:
        return None
    stand_in = importlib.util.find_spec("pkg_resources") is None
    if stand_in:
        def resource_filename(package: str, name: str) -> str:
            return str(Path(importlib.util.find_spec(package).origin).parent / name)

        sys.modules["pkg_resources"] = types.SimpleNamespace(resource_filename=resource_filename)
    try:
        import imagecorruptions
    finally:
        if stand_in:  # it has bound the function by name; nothing else may see the stand-in
            del sys.modules["pkg_resources"]
    return imagecorruptions
