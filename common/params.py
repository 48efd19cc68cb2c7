"""Both networks as one parameter message, the learner's broadcast and the actors' update.

Names are prefixed by network ("controller." / "meta."), so a Params message carries Q1 and Q2
together and one version number orders them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from torch import nn

from hdqn.common.networks import check_arrays, load_arrays, to_arrays

PREFIXES = ("controller.", "meta.")


def pack_networks(controller: nn.Module, meta: nn.Module,
                  dtype: str = "float32") -> dict[str, np.ndarray]:
    arrays = {f"controller.{k}": v for k, v in to_arrays(controller, dtype).items()}
    arrays.update({f"meta.{k}": v for k, v in to_arrays(meta, dtype).items()})
    return arrays


def unpack_networks(arrays: Mapping[str, np.ndarray], controller: nn.Module,
                    meta: nn.Module) -> None:
    """Load both or neither: every array is validated before either network changes."""
    stray = [name for name in arrays if not name.startswith(PREFIXES)]
    if stray:
        raise ValueError(f"parameters {stray[:3]} belong to neither network")
    parts = [{k[len(p):]: v for k, v in arrays.items() if k.startswith(p)} for p in PREFIXES]
    for module, part in zip((controller, meta), parts, strict=True):
        check_arrays(module, part)
    for module, part in zip((controller, meta), parts, strict=True):
        load_arrays(module, part)
