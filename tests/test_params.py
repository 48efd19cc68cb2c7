"""Both networks through the wire's parameter message and back, bit for bit."""

import numpy as np
import pytest
import torch

from hdqn.common.config import load_config
from hdqn.common.domains import make_domain
from hdqn.common.model.params import pack_networks, unpack_networks
from hdqn.common.transport import codec
from hdqn.common.transport.messages import Params, Sender

DOMAIN = make_domain(load_config())
LEARNER = Sender("run", "learner", "0")


def ControllerQ():
    return DOMAIN.controller_network()


def MetaQ(n_goals: int):
    return DOMAIN.state_network(n_goals)


def _networks(controller, meta) -> dict:
    return {"controller": controller, "meta": meta}


def _through_the_wire(controller, meta, dtype="float32"):
    message = Params(LEARNER, 7, pack_networks(_networks(controller, meta), dtype), epsilon=0.5,
                     phase=2, env_steps=123, updates=45)
    return codec.decode(codec.encode(message), expected=Params)


def test_parameters_load_bit_for_bit_into_identical_networks():
    torch.manual_seed(0)
    controller, meta = ControllerQ(), MetaQ(6)
    received = _through_the_wire(controller, meta)
    assert (received.version, received.epsilon, received.phase) == (7, 0.5, 2)
    torch.manual_seed(1)
    fresh_controller, fresh_meta = ControllerQ(), MetaQ(6)
    unpack_networks(received.arrays, _networks(fresh_controller, fresh_meta))
    for original, loaded in ((controller, fresh_controller), (meta, fresh_meta)):
        for (name, a), b in zip(original.state_dict().items(), loaded.state_dict().values(),
                                strict=True):
            assert torch.equal(a, b), name


def test_float16_broadcast_is_close_and_smaller():
    controller, meta = ControllerQ(), MetaQ(6)
    full = codec.encode(Params(LEARNER, 1, pack_networks(_networks(controller, meta)), 1.0, 1,
                               0, 0))
    received = _through_the_wire(controller, meta, "float16")
    assert all(a.dtype == np.float16 for a in received.arrays.values())
    fresh_controller, fresh_meta = ControllerQ(), MetaQ(6)
    unpack_networks(received.arrays, _networks(fresh_controller, fresh_meta))
    frames = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.allclose(meta(frames), fresh_meta(frames), atol=1e-2)
    assert len(codec.encode(Params(LEARNER, 1, received.arrays, 1.0, 1, 0, 0))) \
        < len(full) * 0.6


def test_parameters_of_another_goal_set_change_neither_network():
    controller, meta = ControllerQ(), MetaQ(6)
    other = pack_networks(_networks(ControllerQ(), MetaQ(7)))
    before = [t.clone() for t in controller.state_dict().values()]
    with pytest.raises(ValueError, match=r"meta|head"):
        unpack_networks(other, _networks(controller, meta))
    assert all(torch.equal(a, b) for a, b in zip(before, controller.state_dict().values(),
                                                 strict=True))
    with pytest.raises(ValueError, match="belong to none of controller, meta"):
        unpack_networks({"stray.weight": np.zeros(1, np.float32)}, _networks(controller, meta))
    with pytest.raises(ValueError, match="missing"):  # a flat DQN's parameters
        unpack_networks(pack_networks({"q": MetaQ(18)}), {"q": MetaQ(18), "meta": meta})
