"""Shared bits of the benchmark scripts: one-core setup and machine info."""

from __future__ import annotations

import os
import platform


def one_core() -> None:
    """Pin numerical libraries to one thread and the process to one core (call before numpy-heavy imports)."""
    from viobench.grid import one_thread_per_process

    one_thread_per_process()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def machine() -> str:
    """CPU model, core count and library versions, for the figures' record."""
    import cv2
    import numpy

    cpu = platform.processor() or "unknown cpu"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}; {os.cpu_count()} cores; python {platform.python_version()}; "
            f"numpy {numpy.__version__}; opencv {cv2.__version__}")


CONSTANT_STEP = (0.0, 0.0, 1.0, 0.0, 0.01, 0.0)  # 1 m forward, 0.01 rad about y, every frame


class ConstantModel:
    """The cheapest model: the same relative pose every frame (runner and executor overhead benchmarks)."""

    def __init__(self):
        import numpy as np

        self.pose = np.array(CONSTANT_STEP)

    def reset(self, info, seed):
        pass

    def step(self, obs):
        return self.pose


def register_constant_model(name: str = "bench-constant") -> str:
    """Register `ConstantModel` under `name` (replacing an earlier registration); returns the name."""
    from viobench.registry import register_model

    register_model(name, override=True)(ConstantModel)
    return name
