"""Q1 and Q2 have the paper's architecture, read their inputs as documented, and travel as
named arrays that load bit for bit or are refused with a message naming the tensor. (Their
inputs are checked by the codec, where data arrives, not here.)"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from hdqn.common.config import load_config
from hdqn.common.domains import make_domain
from hdqn.common.model.networks import check_arrays, load_arrays, pick_device, to_arrays

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DOMAIN = make_domain(load_config())


def ControllerQ():
    return DOMAIN.controller_network()


def MetaQ(n_goals: int):
    return DOMAIN.state_network(n_goals)


def load(module: torch.nn.Module, arrays: dict) -> None:
    check_arrays(module, arrays)
    load_arrays(module, arrays)

# The Nature DQN network for 18 actions has 1,693,362 parameters; the mask channel adds one
# 8x8 filter plane per first-layer filter (32 * 64).
NATURE_DQN_PARAMETERS = 1_693_362


def _frames(batch: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 4, 84, 84), dtype=torch.uint8, generator=generator)


def _box_mask(batch: int, top: int, left: int, size: int = 8) -> torch.Tensor:
    mask = torch.zeros(batch, 84, 84, dtype=torch.uint8)
    mask[:, top:top + size, left:left + size] = 1
    return mask


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_architecture_is_the_dqn_stack_with_one_output_per_action_or_goal():
    controller, meta = ControllerQ(), MetaQ(n_goals=6)
    assert controller(_frames(3), _box_mask(3, 10, 10)).shape == (3, 18)
    assert meta(_frames(3)).shape == (3, 6)
    assert _count(MetaQ(n_goals=18)) == NATURE_DQN_PARAMETERS
    assert _count(ControllerQ()) == NATURE_DQN_PARAMETERS + 32 * 64
    convs = [m for m in controller.torso if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (32, (8, 8), (4, 4)), (64, (4, 4), (2, 2)), (64, (3, 3), (1, 1))]
    assert convs[0].in_channels == 5


def test_frames_are_scaled_to_unit_range_and_the_mask_stays_binary():
    controller = ControllerQ()
    seen = []
    controller.torso.register_forward_pre_hook(lambda _module, args: seen.append(args[0]))
    frames = torch.full((2, 4, 84, 84), 255, dtype=torch.uint8)
    controller(frames, _box_mask(2, 20, 30))
    first_layer_input = seen[0]
    assert first_layer_input.shape == (2, 5, 84, 84)
    assert torch.equal(first_layer_input[:, :4], torch.ones(2, 4, 84, 84))
    assert torch.equal(first_layer_input[:, 4], _box_mask(2, 20, 30).float())


def test_the_controller_output_depends_on_the_goal_mask():
    controller, frames = ControllerQ(), _frames(2)
    left, right = controller(frames, _box_mask(2, 40, 5)), controller(frames, _box_mask(2, 40, 70))
    assert not torch.allclose(left, right)


def test_float32_arrays_load_bit_for_bit_into_a_fresh_network():
    torch.manual_seed(1)
    source = ControllerQ()
    torch.manual_seed(2)
    fresh = ControllerQ()
    arrays = to_arrays(source)
    assert list(arrays) == list(source.state_dict())
    assert all(a.dtype == np.float32 and a.flags.c_contiguous for a in arrays.values())
    # As the wire delivers them: read-only views over received bytes.
    received = {name: np.frombuffer(a.tobytes(), dtype=a.dtype).reshape(a.shape)
                for name, a in arrays.items()}
    load(fresh, received)
    for name, tensor in fresh.state_dict().items():
        assert torch.equal(tensor, source.state_dict()[name]), name
    frames, mask = _frames(4), _box_mask(4, 30, 30)
    assert torch.equal(fresh(frames, mask), source(frames, mask))


def test_float16_arrays_carry_the_half_precision_parameters():
    source, fresh = MetaQ(n_goals=6), MetaQ(n_goals=6)
    arrays = to_arrays(source, dtype="float16")
    assert all(a.dtype == np.float16 for a in arrays.values())
    load(fresh, arrays)
    for name, tensor in fresh.state_dict().items():
        assert torch.equal(tensor, source.state_dict()[name].half().float()), name


def test_arrays_are_copies_that_later_training_does_not_change():
    network = MetaQ(n_goals=6)
    arrays = to_arrays(network)
    before = arrays["head.bias"].copy()
    with torch.no_grad():
        network.head.bias.add_(1.0)
    assert np.array_equal(arrays["head.bias"], before)


def _mutated(arrays: dict[str, np.ndarray], name: str, value) -> dict[str, np.ndarray]:
    changed = dict(arrays)
    if value is None:
        del changed[name]
    else:
        changed[name] = value
    return changed


@pytest.mark.parametrize("change, fragment", [
    (lambda a: _mutated(a, "head.weight", None), "missing \\['head.weight'\\]"),
    (lambda a: {**a, "head.extra": a["head.bias"]}, "unexpected \\['head.extra'\\]"),
    (lambda a: _mutated(a, "head.weight", np.zeros((7, 512), np.float32)),
     "'head.weight' has shape \\(7, 512\\), StateQ needs \\(6, 512\\)"),
    (lambda a: _mutated(a, "head.bias", a["head.bias"].astype(np.float64)),
     "'head.bias': expected a numpy array of float32 or float16"),
    (lambda a: _mutated(a, "head.bias", a["head.bias"].astype(np.float16)), "mix dtypes"),
    (lambda a: _mutated(a, "head.bias", [0.0] * 6), "'head.bias': expected a numpy array"),
])
def test_parameters_of_another_shape_name_or_dtype_are_refused_and_nothing_loads(change,
                                                                                  fragment):
    target = MetaQ(n_goals=6)
    before = {name: t.clone() for name, t in target.state_dict().items()}
    arrays = to_arrays(MetaQ(n_goals=6))
    with pytest.raises(ValueError, match=fragment):
        load(target, change(arrays))
    for name, tensor in target.state_dict().items():
        assert torch.equal(tensor, before[name]), name


def test_a_controller_refuses_meta_controller_parameters():
    with pytest.raises(ValueError, match=re.escape("torso.0.weight")):
        load(ControllerQ(), to_arrays(MetaQ(n_goals=18)))


def test_device_choice():
    assert pick_device("cpu") == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert pick_device("auto").type == expected
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            pick_device("cuda")
    with pytest.raises(ValueError, match="cpu, cuda, auto"):
        pick_device("tpu")
