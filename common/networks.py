"""The controller Q1(s, a; g) and meta-controller Q2(s, g) of the paper's Figure 4(b).

Both use the DQN convolution stack (32x8x8/4, 64x4x4/2, 64x3x3/1, 512 hidden, ReLU) on 84x84
inputs. Q1 sees the four frames plus a fifth channel, the binary mask of the goal's box; Q2 sees
the four frames only. Frames travel and are stored as uint8; they are scaled to [0, 1] inside
`forward`, so the wire and the replay memory never carry floats. The mask stays 0/1.

`to_arrays` / `load_arrays` turn parameters into named numpy arrays for the wire codec and
back, validating every name, shape and dtype, so an actor can never load parameters of another
architecture by accident.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

FRAME_SIZE = 84
FRAME_STACK = 4
N_ACTIONS = 18
HIDDEN = 512
WIRE_DTYPES = ("float32", "float16")


def dqn_torso(in_channels: int) -> nn.Sequential:
    """The DQN (Nature 2015) convolution stack and its 512-unit hidden layer."""
    return nn.Sequential(
        nn.Conv2d(in_channels, 32, kernel_size=8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, kernel_size=4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, kernel_size=3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(64 * 7 * 7, HIDDEN),
        nn.ReLU(),
    )


def _check_frames(frames: torch.Tensor, frame_stack: int) -> None:
    if frames.dtype != torch.uint8 or frames.dim() != 4 or tuple(frames.shape[1:]) != (
            frame_stack, FRAME_SIZE, FRAME_SIZE):
        raise ValueError(f"frames: expected uint8 (B, {frame_stack}, {FRAME_SIZE}, {FRAME_SIZE}),"
                         f" got {frames.dtype} {tuple(frames.shape)}")


class ControllerQ(nn.Module):
    """Q1(s, a; g): four frames and the goal mask in, one value per action out."""

    def __init__(self, n_actions: int = N_ACTIONS, frame_stack: int = FRAME_STACK) -> None:
        super().__init__()
        if n_actions < 1 or frame_stack < 1:
            raise ValueError(f"ControllerQ: n_actions and frame_stack must be >= 1, got "
                             f"{n_actions} and {frame_stack}")
        self.n_actions = n_actions
        self.frame_stack = frame_stack
        self.torso = dqn_torso(frame_stack + 1)
        self.head = nn.Linear(HIDDEN, n_actions)

    def forward(self, frames: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """frames uint8 (B, 4, 84, 84), mask uint8 0/1 (B, 84, 84) -> Q values (B, n_actions)."""
        _check_frames(frames, self.frame_stack)
        if mask.dtype != torch.uint8 or tuple(mask.shape) != (frames.shape[0], FRAME_SIZE,
                                                              FRAME_SIZE):
            raise ValueError(f"mask: expected uint8 ({frames.shape[0]}, {FRAME_SIZE}, "
                             f"{FRAME_SIZE}), got {mask.dtype} {tuple(mask.shape)}")
        x = torch.cat([frames.float() / 255.0, mask.unsqueeze(1).float()], dim=1)
        return self.head(self.torso(x))


def _in_place(layers: list[nn.Module]) -> list[Callable[[torch.Tensor], torch.Tensor]]:
    """The layers, with ReLUs applied in place (nothing else holds these activations)."""
    return [torch.relu_ if isinstance(layer, nn.ReLU) else layer for layer in layers]


class ControllerInference:
    """Q1 for acting: `ControllerQ`'s values (to float rounding) for less work per call.

    The first convolution is linear, so conv1([frames / 255, mask]) equals
    conv(frames, W_frames / 255) + (conv(mask, W_mask) + bias). The bracket depends on the goal
    alone: it is computed once per goal, and the 1/255 is folded into the weights, so a call
    concatenates nothing, divides nothing and convolves four channels instead of five. For
    batches of two and more, the hidden layer's 6.4 MB weight is reordered once for oneDNN
    rather than by every call (a quarter to a third off that layer where torch has oneDNN; a
    single row is as fast as it is). The other layers are the controller's own,
    their ReLUs in place. What is derived is rebuilt when the parameters it comes from change
    (a parameter load or an optimiser step bumps their version counters; writes through `.data`
    are not seen), a few ms. The controller itself trains and loads as before: this only reads
    it.
    """

    def __init__(self, controller: ControllerQ, goal_masks: np.ndarray) -> None:
        if goal_masks.dtype != np.uint8 or goal_masks.ndim != 3 or goal_masks.shape[1:] != (
                FRAME_SIZE, FRAME_SIZE) or not len(goal_masks) or goal_masks.max() > 1:
            raise ValueError(f"goal masks: expected uint8 0/1 (G, {FRAME_SIZE}, {FRAME_SIZE}) "
                             f"with G >= 1, got {goal_masks.dtype} {goal_masks.shape}")
        self.controller = controller
        self.n_goals = len(goal_masks)
        self._masks = torch.from_numpy(np.array(goal_masks, np.float32)).unsqueeze(1)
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
        self._hidden_weight = torch.empty(0)
        self._gathered = torch.empty(0)  # the batch's goal terms; reused, grown as needed

    def _rebuild_if_changed(self) -> None:
        source = tuple((tensor.data_ptr(), tensor._version) for tensor in self._sources)
        if source == self._built_from:
            return
        with torch.no_grad():
            weight, bias = self._first.weight, self._first.bias
            frame_stack = self.controller.frame_stack
            self._frame_weight = (weight[:, :frame_stack] / 255.0).contiguous()
            self._goal_terms = F.conv2d(self._masks, weight[:, frame_stack:], bias,
                                        stride=self._first.stride)
            if torch.backends.mkldnn.is_available():
                self._hidden_weight = self._hidden.weight.detach().to_mkldnn()
        self._built_from = source

    def _hidden_layer(self, x: torch.Tensor) -> torch.Tensor:
        if self._hidden_weight.is_mkldnn and len(x) > 1:
            return torch.ops.aten.mkldnn_linear(x.to_mkldnn(), self._hidden_weight,
                                                self._hidden.bias.detach()).to_dense()
        return self._hidden(x)

    def __call__(self, frames: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """frames uint8 (B, 4, 84, 84), goals int64 (B,) -> Q values (B, n_actions)."""
        _check_frames(frames, self.controller.frame_stack)
        if goals.dtype != torch.int64 or tuple(goals.shape) != (frames.shape[0],):
            raise ValueError(f"goals: expected int64 ({frames.shape[0]},), got {goals.dtype} "
                             f"{tuple(goals.shape)}")
        ids = goals.tolist()
        if ids and (min(ids) < 0 or max(ids) >= self.n_goals):
            raise ValueError(f"goals must lie in [0, {self.n_goals}), got {min(ids)}..{max(ids)}")
        self._rebuild_if_changed()
        with torch.no_grad():
            x = F.conv2d(frames.float(), self._frame_weight, stride=self._first.stride)
            if len(self._gathered) < len(ids):
                with torch.inference_mode(False):  # writable inside inference mode and out
                    self._gathered = torch.empty(len(ids), *self._goal_terms.shape[1:])
            x += torch.index_select(self._goal_terms, 0, goals, out=self._gathered[:len(ids)])
            for layer in self._convolutions:
                x = layer(x)
            x = self._hidden_layer(x)
            for layer in self._output:
                x = layer(x)
            return x


class MetaQ(nn.Module):
    """Q2(s, g): four frames in, one value per goal out."""

    def __init__(self, n_goals: int, frame_stack: int = FRAME_STACK) -> None:
        super().__init__()
        if n_goals < 1 or frame_stack < 1:
            raise ValueError(f"MetaQ: n_goals and frame_stack must be >= 1, got {n_goals} and "
                             f"{frame_stack}")
        self.n_goals = n_goals
        self.frame_stack = frame_stack
        self.torso = dqn_torso(frame_stack)
        self.head = nn.Linear(HIDDEN, n_goals)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames uint8 (B, 4, 84, 84) -> Q values (B, n_goals)."""
        _check_frames(frames, self.frame_stack)
        return self.head(self.torso(frames.float() / 255.0))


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


def load_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """Load arrays from `to_arrays` into module, or raise ValueError naming the bad tensor.

    Everything is checked before anything is copied, so a rejected message leaves the module as
    it was. All arrays must share one wire dtype (float32 loads bit for bit; float16 is widened).
    """
    check_arrays(module, arrays)
    with torch.no_grad():
        for name, tensor in module.state_dict().items():
            tensor.copy_(torch.tensor(arrays[name]))  # a copy: wire arrays are read-only


def check_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """The checks of `load_arrays`, changing nothing: names, shapes, one wire dtype, finite."""
    state = module.state_dict()
    missing = [name for name in state if name not in arrays]
    unexpected = [name for name in arrays if name not in state]
    if missing or unexpected:
        raise ValueError(f"parameters do not match {type(module).__name__}: missing "
                         f"{missing or 'none'}, unexpected {unexpected or 'none'}")
    dtypes = set()
    for name, expected in state.items():
        array = arrays[name]
        if not isinstance(array, np.ndarray):
            raise ValueError(f"parameter {name!r}: expected a numpy array, got "
                             f"{type(array).__name__}")
        if array.dtype.name not in WIRE_DTYPES:
            raise ValueError(f"parameter {name!r}: dtype must be one of {', '.join(WIRE_DTYPES)},"
                             f" got {array.dtype}")
        if array.shape != tuple(expected.shape):
            raise ValueError(f"parameter {name!r}: expected shape {tuple(expected.shape)}, got "
                             f"{array.shape}")
        if not np.isfinite(array).all():
            raise ValueError(f"parameter {name!r}: holds NaN or infinite values")
        dtypes.add(array.dtype.name)
    if len(dtypes) > 1:
        raise ValueError(f"parameters mix dtypes {sorted(dtypes)}; expected one wire dtype")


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
