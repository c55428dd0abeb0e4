"""viobench: visual-inertial odometry under sensor degradation, on KITTI."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("viobench")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

ENV_ID = "viobench/KITTI-v0"


def _register_envs() -> None:
    """Register `viobench/KITTI-v0` with Gymnasium on `import viobench` (the env module loads on make)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="viobench.env:make_kitti_env", nondeterministic=False)


_register_envs()

__all__ = ["ENV_ID", "__version__"]
