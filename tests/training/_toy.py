"""Toy-scale helpers of the training tests: a tiny MT-PCR and a few small synthetic pairs in network units."""

from __future__ import annotations

import numpy as np

TOY_BACKBONE = dict(num_stages=4, input_dim=1, init_dim=8, output_dim=16, kernel_size=15, group_norm=4,
                    voxel_size=0.3, radius_multiplier=3.0, sigma_multiplier=2.0, neighbor_limits=[10, 10, 10, 10])
"""A KPConv-FPN four times thinner than ``cpu-small``'s, at its 0.3 voxel."""

TOY_CONFIG = {"preset": "cpu-small", "backbone": {**TOY_BACKBONE, "max_points": 400},
              "coarse": {"num_blocks": 1, "orders": ["z"]}}
"""MTPCRRegistrator ``config`` of the tests (about one second per training step on one busy core)."""

DATA_VOXEL = 0.025
"""Voxel of the synthetic pairs (metres, 3DMatch-like)."""


def toy_config():
    """The :class:`~pcreg.models.MTPCRConfig` of :data:`TOY_CONFIG`."""
    from pcreg.models import MTPCRConfig

    return MTPCRConfig.from_dict(TOY_CONFIG)


def toy_model(seed: int = 0, config=None):
    """A freshly initialised toy MT-PCR (initialisation seeded locally)."""
    import torch

    from pcreg.models import MTPCR

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return MTPCR(config or toy_config())


def metre_pairs(n: int = 3, seed: int = 0):
    """``n`` small synthetic indoor pairs in metres (2.5 cm voxels, rotations up to 30 degrees)."""
    from pcreg.data import SyntheticScenes

    scenes = SyntheticScenes(n, voxel_size=DATA_VOXEL, max_rotation=30.0, image_size=(64, 48), random_state=seed)
    return [scenes[i] for i in range(n)]


def network_pairs(n: int = 3, seed: int = 0):
    """:func:`metre_pairs` scaled to the network's unit (model voxel / data voxel = 12)."""
    from pcreg.data import RegistrationPair

    s = TOY_BACKBONE["voxel_size"] / DATA_VOXEL
    out = []
    for p in metre_pairs(n, seed):
        T = p.T_target_source.copy()
        T[:3, 3] *= s
        out.append(RegistrationPair(p.source * s, p.target * s, T, name=p.name))
    return out


def flat_weights(model) -> np.ndarray:
    """All parameters and buffers of ``model``, flattened in state-dict order (float64)."""
    return np.concatenate([v.detach().cpu().double().numpy().ravel() for v in model.state_dict().values()])
