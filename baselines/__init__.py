"""viobench.baselines: the built-in models, registered on import (see docs/BASELINES.md, docs/TRAINING.md).

Classical:
- `stereo-vo`: frame-to-frame stereo visual odometry (LK + stereo triangulation + PnP-RANSAC);
- `imu-only`:  strapdown IMU integration (velocity from the first stereo pair);
- `ukf-vio`:   loosely coupled UKF: IMU propagation, stereo-VO relative-pose update (`viobench.ukf`).

Real systems (the extra `viobench[orbslam3]`):
- `orbslam3-stereo`, `orbslam3-stereo-inertial`: ORB-SLAM3 through pyorbslam3, online poses
  (`viobench.baselines.orbslam3`, settings from the sequence in `orbslam3_settings`, vocabulary `orb_vocab`).

Learned (need trained weights: `viobench train --model M`; torch loads only when one is built):
- `proposed` and its ablation variants `proposed-standard-fusion`, `proposed-adaptive-fusion`,
  `proposed-uncertainty-loss`, `proposed-vision-only` (`viobench.baselines.proposed`);
- the peers `deepvo`, `selectfusion-soft`, `selectfusion-hard` (`viobench.baselines.learned_peers`, `peer_runtime`).
"""

from viobench.baselines import (  # noqa: F401  (register the models)
    imu_only,
    orbslam3,
    proposed,
    stereo_vo,
    ukf_vio,
)
from viobench.baselines.episode import run_episode

from viobench.model_api import register_model

__all__ = ["run_episode"]

_PEERS = {
    "deepvo": ((), "DeepVO-style CNN + LSTM visual odometry (Wang et al. 2017), scaled down; learned"),
    "selectfusion-soft": (("imu",), "Selective sensor fusion, soft sigmoid mask + LSTM (Chen et al. 2019); learned"),
    "selectfusion-hard": (("imu",), "Selective sensor fusion, hard Gumbel mask + LSTM (Chen et al. 2019); learned"),
}


class PeerFactory:
    """Builds the runtime model of one learned peer (torch loads here, not on import); picklable by reference,
    so a worker process can receive it."""

    def __init__(self, name: str):
        self.name = name

    def __call__(self, **cfg):
        from viobench.baselines.peer_runtime import PeerVio

        return PeerVio(model=self.name, **cfg)

    def __reduce__(self):
        return (PeerFactory, (self.name,))


for _name, (_req, _desc) in _PEERS.items():
    register_model(_name, requires=_req, description=_desc)(PeerFactory(_name))
