"""A run's networks as one parameter message: the learner's broadcast, the actors' update.

Names are prefixed by network ("controller.", "meta.", or "q." for flat DQN), so one Params
message carries every network and one version number orders them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from torch import nn

from hdqn.common.model.networks import check_arrays, load_arrays, to_arrays


def pack_networks(networks: Mapping[str, nn.Module],
                  dtype: str = "float32") -> dict[str, np.ndarray]:
    return {f"{name}.{key}": value for name, network in networks.items()
            for key, value in to_arrays(network, dtype).items()}


def unpack_networks(arrays: Mapping[str, np.ndarray], networks: Mapping[str, nn.Module]) -> None:
    """Load every network or none: all arrays are checked before any network changes."""
    prefixes = tuple(f"{name}." for name in networks)
    stray = [name for name in arrays if not name.startswith(prefixes)]
    if stray:
        raise ValueError(f"parameters {stray[:3]} belong to none of {', '.join(networks)}")
    parts = {name: {key[len(name) + 1:]: value for key, value in arrays.items()
                    if key.startswith(f"{name}.")} for name in networks}
    for name, network in networks.items():
        check_arrays(network, parts[name])
    for name, network in networks.items():
        load_arrays(network, parts[name])
