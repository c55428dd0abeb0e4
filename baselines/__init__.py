"""viobench.baselines: the classical baselines, registered on import (see docs/BASELINES.md).

- `stereo-vo`: frame-to-frame stereo visual odometry (LK + stereo triangulation + PnP-RANSAC);
- `imu-only`:  strapdown IMU integration (velocity from the first stereo pair);
- `ukf-vio`:   loosely coupled UKF: IMU propagation, stereo-VO relative-pose update (`viobench.ukf`).
"""

from viobench.baselines import imu_only, stereo_vo, ukf_vio  # noqa: F401  (register the models)
from viobench.baselines.episode import run_episode

__all__ = ["run_episode"]
