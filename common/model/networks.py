"""The Q-networks: Q1(s, a; g) sees the state and the goal's mask, Q(s, .) sees the state.

A state is a stack of uint8 frames, (B, stack, *frame), as the replay memory stores it; a
network turns it into image channels, (B, stack * C, H, W) scaled by its domain's
`pixel_scale` (1/255 for Atari screens, 1 for 0/1 planes), so the wire and the memory never
carry floats. Q1 adds the goal mask (B, H, W) as one more channel: the paper's Figure 4(b).
The torso that follows (ending in a hidden layer) is the domain's choice: the DQN convolution
stack for 84x84 screens (`atari_torso`), two fully connected layers for grids (`grid_torso`).
`StateQ` is both Q2(s, g) over goals and the flat DQN baseline's Q(s, a) over actions.

Networks trust their inputs: the codec checked every array that reached them.
`to_arrays` / `load_arrays` turn parameters into named numpy arrays for the wire and back,
checking names, shapes and dtypes, so an actor never loads another architecture's parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

WIRE_DTYPES = ("float32", "float16")


def atari_torso(in_channels: int, hidden: int = 512) -> nn.Sequential:
    """The DQN (Nature 2015) convolution stack for 84x84 inputs and its hidden layer."""
    return nn.Sequential(
        nn.Conv2d(in_channels, 32, kernel_size=8, stride=4), nn.ReLU(),
        nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),
        nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),
        nn.Flatten(), nn.Linear(64 * 7 * 7, hidden), nn.ReLU(),
    )


def grid_torso(in_channels: int, height: int, width: int, hidden: int = 256) -> nn.Sequential:
    """Two fully connected layers over every plane of every cell: a grid of entities is small,
    each cell's place matters, and on a CPU core this learns at four times the updates per
    second of a 3x3 convolution stack (370 against 99 on 8x8, batch 64)."""
    return nn.Sequential(
        nn.Flatten(), nn.Linear(in_channels * height * width, hidden), nn.ReLU(),
        nn.Linear(hidden, hidden), nn.ReLU(),
    )


Torso = Callable[[int], nn.Sequential]  # in_channels -> torso ending in its hidden layer


def _channels(state: torch.Tensor, scale: float) -> torch.Tensor:
    return state.flatten(1, -3).float().mul_(scale)


class ControllerQ(nn.Module):
    """Q1(s, a; g): the state's channels and the goal mask in, one value per action out."""

    def __init__(self, torso: Torso, state_channels: int, n_actions: int, pixel_scale: float,
                 hidden: int) -> None:
        super().__init__()
        self.state_channels = state_channels
        self.n_actions = n_actions
        self.pixel_scale = pixel_scale
        self.torso = torso(state_channels + 1)
        self.head = nn.Linear(hidden, n_actions)

    def forward(self, state: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """state uint8 (B, stack, *frame), mask uint8 0/1 (B, H, W) -> (B, n_actions)."""
        x = torch.cat([_channels(state, self.pixel_scale), mask.unsqueeze(1).float()], dim=1)
        return self.head(self.torso(x))


class StateQ(nn.Module):
    """Q(s, .): the state's channels in, one value per choice (goal or action) out."""

    def __init__(self, torso: Torso, state_channels: int, n_outputs: int, pixel_scale: float,
                 hidden: int) -> None:
        super().__init__()
        self.state_channels = state_channels
        self.n_outputs = n_outputs
        self.pixel_scale = pixel_scale
        self.torso = torso(state_channels)
        self.head = nn.Linear(hidden, n_outputs)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """state uint8 (B, stack, *frame) -> (B, n_outputs)."""
        return self.head(self.torso(_channels(state, self.pixel_scale)))


def _in_place(layers: list[nn.Module]) -> list[Callable[[torch.Tensor], torch.Tensor]]:
    """The layers, with ReLUs applied in place (nothing else holds these activations)."""
    return [torch.relu_ if isinstance(layer, nn.ReLU) else layer for layer in layers]


class ControllerInference:
    """Q1 for acting, when each goal's mask is fixed: `ControllerQ`'s values (to float
    rounding) for less work per call.

    The first convolution is linear, so conv1([scale * frames, mask]) equals
    conv(frames, scale * W_frames) + (conv(mask, W_mask) + bias). The bracket depends on the
    goal alone: it is computed once per goal, and the scale is folded into the weights, so a
    call concatenates nothing, scales nothing and convolves the state's channels only. The
    hidden layer's weight is transposed once, so that the layer is one plain matrix product
    x @ W^T with W^T contiguous: measured at batch 1 to 8 on a CPU, about half the time of
    `F.linear` or oneDNN with a reordered weight (the layer streams 6.4 MB of weights a call,
    so an actor that pipelines two half batches pays it twice). The other layers are the
    controller's own, their ReLUs in place. What is derived is rebuilt when the
    parameters it comes from change (a parameter load or an optimiser step bumps their version
    counters; writes through `.data` are not seen), a few ms.
    """

    def __init__(self, controller: ControllerQ, goal_masks: np.ndarray) -> None:
        self.controller = controller
        self.n_goals = len(goal_masks)
        device = controller.head.weight.device
        self._masks = torch.from_numpy(np.array(goal_masks, np.float32)).unsqueeze(1).to(device)
        torso = list(controller.torso)
        hidden_at = next(i for i, layer in enumerate(torso) if isinstance(layer, nn.Linear))
        self._first, self._hidden = torso[0], torso[hidden_at]
        self._convolutions = _in_place(torso[1:hidden_at])
        self._output = _in_place([*torso[hidden_at + 1:], controller.head])
        self._sources = (self._first.weight, self._first.bias, self._hidden.weight,
                         self._hidden.bias)
        self._built_from: tuple[tuple[int, int], ...] | None = None
        self._frame_weight = torch.empty(0)
        self._goal_terms = torch.empty(0)
        self._hidden_weight_t = torch.empty(0)
        self._gathered = torch.empty(0)  # the batch's goal terms; reused, grown as needed

    def _rebuild_if_changed(self) -> None:
        source = tuple((tensor.data_ptr(), tensor._version) for tensor in self._sources)
        if source == self._built_from:
            return
        with torch.no_grad():
            weight, bias = self._first.weight, self._first.bias
            channels = self.controller.state_channels
            self._frame_weight = (weight[:, :channels] * self.controller.pixel_scale).contiguous()
            self._goal_terms = F.conv2d(self._masks, weight[:, channels:], bias,
                                        stride=self._first.stride, padding=self._first.padding)
            self._hidden_weight_t = self._hidden.weight.detach().t().contiguous()
        self._built_from = source

    def _hidden_layer(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self._hidden.bias.detach(), x, self._hidden_weight_t)

    def __call__(self, state: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """state uint8 (B, stack, *frame), goals int64 (B,) -> Q values (B, n_actions)."""
        self._rebuild_if_changed()
        with torch.no_grad():
            x = F.conv2d(state.flatten(1, -3).float(), self._frame_weight,
                         stride=self._first.stride, padding=self._first.padding)
            if len(self._gathered) < len(goals):
                with torch.inference_mode(False):  # writable inside inference mode and out
                    self._gathered = torch.empty(len(goals), *self._goal_terms.shape[1:],
                                                 device=self._goal_terms.device)
            x += torch.index_select(self._goal_terms, 0, goals, out=self._gathered[:len(goals)])
            for layer in self._convolutions:
                x = layer(x)
            x = self._hidden_layer(x)
            for layer in self._output:
                x = layer(x)
            return x


def to_arrays(module: nn.Module, dtype: str = "float32") -> dict[str, np.ndarray]:
    """The module's state as named, contiguous numpy copies in state_dict order.

    The arrays are copies: the learner may keep training while the codec sends them.
    """
    if dtype not in WIRE_DTYPES:
        raise ValueError(f"to_arrays: dtype must be one of {', '.join(WIRE_DTYPES)}, got {dtype!r}")
    torch_dtype = getattr(torch, dtype)
    return {
        name: tensor.detach().to(device="cpu", dtype=torch_dtype, copy=True).contiguous().numpy()
        for name, tensor in module.state_dict().items()
    }


def misfit(module: nn.Module, given: Mapping[str, Any]) -> str | None:
    """What keeps `given` (tensor or array by name: a checkpoint's network, a broadcast's
    parameters) from loading into `module`, or None when its names and shapes fit."""
    state = module.state_dict()
    if not isinstance(given, Mapping):
        return f"expected the tensors of {type(module).__name__}, got {type(given).__name__}"
    missing = [name for name in state if name not in given]
    unexpected = [name for name in given if name not in state]
    if missing or unexpected:
        return (f"the tensors do not match {type(module).__name__}: missing "
                f"{missing or 'none'}, unexpected {unexpected or 'none'}")
    for name, expected in state.items():
        shape = getattr(given[name], "shape", None)
        if shape is None or tuple(shape) != tuple(expected.shape):
            return (f"tensor {name!r} has shape {None if shape is None else tuple(shape)}, "
                    f"{type(module).__name__} needs {tuple(expected.shape)}")
    return None


def check_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """ValueError unless a broadcast's `arrays` fit `module`: names, shapes, one wire dtype."""
    dtypes = set()
    for name, array in arrays.items():
        if not isinstance(array, np.ndarray) or array.dtype.name not in WIRE_DTYPES:
            raise ValueError(f"parameter {name!r}: expected a numpy array of "
                             f"{' or '.join(WIRE_DTYPES)}")
        dtypes.add(array.dtype.name)
    problem = misfit(module, arrays)
    if problem:
        raise ValueError(f"parameters: {problem}")
    if len(dtypes) > 1:
        raise ValueError(f"parameters mix dtypes {sorted(dtypes)}; expected one wire dtype")


def load_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """Copy arrays that `check_arrays` accepted into module (float16 is widened)."""
    with torch.no_grad():
        for name, tensor in module.state_dict().items():
            tensor.copy_(torch.from_numpy(np.array(arrays[name])))  # wire arrays are read-only


def prepare_torch(threads: int) -> None:
    """How every process computes: `threads` CPU threads, and denormal floats flushed to zero,
    without which Adam's decaying moments and soft target updates fall into denormals and an
    update costs several times more on a CPU."""
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)


def pick_device(name: str) -> torch.device:
    """'cpu', 'cuda' or 'auto' (cuda when available) as a torch device; cuda must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' asked for, but torch sees no CUDA device (this torch "
                             f"build: {torch.__version__}); use 'cpu' or 'auto'")
        return torch.device("cuda")
    raise ValueError(f"device must be one of cpu, cuda, auto; got {name!r}")
