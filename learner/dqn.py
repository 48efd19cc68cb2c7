"""The DQN update of Q1 (controller) and Q2 (meta-controller), the maths in one place.

    controller:  y = r + gamma * (1 - done) * max_a' Q1_target(s', a'; g)
    meta:        y = scale * F + gamma_N * (1 - terminal) * max_g' Q2_target(s_N, g')
                 gamma_N = gamma (the paper's equation) or gamma**N (meta_discount_by_steps)
                 scale = meta_reward_scale (1, the paper, by default)
    Double DQN:  max_x Q_target(s', x)  becomes  Q_target(s', argmax_x Q_online(s', x))
    loss:        mean Huber_delta(Q_online(s, chosen) - y)  (delta 0: mean squared error)
    target net:  a hard copy every C updates, or Polyak averaging with tau after every update

A `DQNLearner` holds one online network, its target network and its optimiser.
`ControllerLearner` and `MetaLearner` only differ in how a replay batch (numpy arrays, as the
replay server sends them) becomes network inputs, chosen indices, rewards and discounts.
"""

from __future__ import annotations

import abc
import copy
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hdqn.common.config import LearnerConfig
from hdqn.common.networks import FRAME_SIZE, FRAME_STACK, N_ACTIONS, ControllerQ, MetaQ

# goal ids (B,) int64 -> goal masks (B, 84, 84) uint8 0/1, built by the Montezuma side.
MaskBuilder = Callable[[np.ndarray], np.ndarray]


class BatchError(ValueError):
    """A replay batch whose keys, shapes, dtypes or values the update cannot use."""


@dataclass(frozen=True)
class TDBatch:
    """One minibatch on the learner's device, in the terms of the TD target."""

    inputs: tuple[torch.Tensor, ...]  # the online network's arguments for s
    next_inputs: tuple[torch.Tensor, ...]  # the same for s' (s_N for the meta-controller)
    chosen: torch.Tensor  # int64 (B,): the action, or the goal, taken in s
    reward: torch.Tensor  # float32 (B,): r, or F summed over the option
    discount: torch.Tensor  # float32 (B,): gamma-power times (1 - terminal)
    weights: torch.Tensor | None = None  # float32 (B,): importance weights (prioritized replay)


def td_targets(online: nn.Module, target: nn.Module, batch: TDBatch,
               double_dqn: bool) -> torch.Tensor:
    """y = reward + discount * value of s' under the target network (no gradient)."""
    with torch.no_grad():
        next_q = target(*batch.next_inputs)
        if double_dqn:
            best = online(*batch.next_inputs).argmax(dim=1, keepdim=True)
            next_value = next_q.gather(1, best).squeeze(1)
        else:
            next_value = next_q.max(dim=1).values
        return batch.reward + batch.discount * next_value


def td_loss(q_chosen: torch.Tensor, targets: torch.Tensor, huber_delta: float,
            weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean Huber loss of the TD errors (squared error when huber_delta is 0), each error
    weighted by its importance weight under prioritized replay."""
    if huber_delta > 0:
        per_item = F.huber_loss(q_chosen, targets, delta=huber_delta, reduction="none")
    else:
        per_item = F.mse_loss(q_chosen, targets, reduction="none")
    return (per_item * weights).mean() if weights is not None else per_item.mean()


def make_optimizer(parameters: Iterable[nn.Parameter], config: LearnerConfig,
                   lr: float) -> torch.optim.Optimizer:
    """DQN's centred RMSprop, or Adam, as the config says."""
    if config.optimizer == "rmsprop":
        return torch.optim.RMSprop(parameters, lr=lr, alpha=config.rmsprop_alpha,
                                   eps=config.rmsprop_eps, centered=True)
    if config.optimizer == "adam":
        return torch.optim.Adam(parameters, lr=lr, eps=config.adam_eps)
    raise ValueError(f"learner.optimizer must be rmsprop or adam, got {config.optimizer!r}")


class DQNLearner(abc.ABC):
    """One Q-function's online network, target network, optimiser and update counter."""

    def __init__(self, online: nn.Module, config: LearnerConfig, lr: float,
                 device: torch.device) -> None:
        self.device = device
        self.online = online.to(device)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer_name = config.optimizer
        self.optimizer = make_optimizer(self.online.parameters(), config, lr)
        self.gamma = config.gamma
        self.double_dqn = config.double_dqn
        self.huber_delta = config.huber_delta
        self.grad_clip = config.grad_clip
        self.target_update_every = config.target_update_every
        self.soft_target_tau = config.soft_target_tau
        self.updates = 0

    @abc.abstractmethod
    def td_batch(self, batch: Mapping[str, np.ndarray]) -> TDBatch:
        """Validate a replay batch (BatchError if unusable) and move it to the device."""

    def update(self, batch: Mapping[str, np.ndarray]) -> dict[str, Any]:
        """One gradient step on a replay batch; returns loss, mean_q, mean_target, grad_norm,
        and td_errors (|y - Q|, numpy (B,)) for the priorities of a prioritized table."""
        return self.update_td(self.td_batch(batch))

    def update_td(self, batch: TDBatch) -> dict[str, Any]:
        """One gradient step on a batch already on the device."""
        q_chosen = self.online(*batch.inputs).gather(1, batch.chosen.unsqueeze(1)).squeeze(1)
        targets = td_targets(self.online, self.target, batch, self.double_dqn)
        loss = td_loss(q_chosen, targets, self.huber_delta, batch.weights)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = self.grad_clip if self.grad_clip > 0 else float("inf")
        grad_norm = nn.utils.clip_grad_norm_(self.online.parameters(), max_norm)
        # One device-to-host transfer for all the figures, before the step so that a diverged
        # update never reaches the parameters (and from there every actor).
        loss_value, mean_q, mean_target, norm = torch.stack(
            [loss.detach(), q_chosen.detach().mean(), targets.mean(), grad_norm]).tolist()
        if not (math.isfinite(loss_value) and math.isfinite(norm)):
            raise FloatingPointError(
                f"{type(self.online).__name__}: non-finite loss {loss_value} or gradient norm "
                f"{norm} at update {self.updates + 1}; the step was not taken")
        self.optimizer.step()
        self.updates += 1
        self._refresh_target()
        return {"loss": loss_value, "mean_q": mean_q, "mean_target": mean_target,
                "grad_norm": norm, "updates": self.updates,
                "td_errors": (targets - q_chosen.detach()).abs().cpu().numpy()}

    def _refresh_target(self) -> None:
        if self.soft_target_tau > 0:
            with torch.no_grad():
                for target, online in zip(self.target.parameters(), self.online.parameters(),
                                          strict=True):
                    target.lerp_(online, self.soft_target_tau)
        elif self.updates % self.target_update_every == 0:
            self.target.load_state_dict(self.online.state_dict())

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: both networks, the optimiser and the counter."""
        return {"online": self.online.state_dict(), "target": self.target.state_dict(),
                "optimizer_name": self.optimizer_name, "optimizer": self.optimizer.state_dict(),
                "updates": self.updates}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore `state_dict()`; ValueError when it belongs to another setup."""
        if state.get("optimizer_name") != self.optimizer_name:
            raise ValueError(f"state has optimiser {state.get('optimizer_name')!r}, this learner "
                             f"uses {self.optimizer_name!r}")
        updates = state.get("updates")
        if not isinstance(updates, int) or updates < 0:
            raise ValueError(f"state has no valid update count: {updates!r}")
        for part in ("online", "target"):  # checked first, so a misfit changes nothing
            _check_module_state(state.get(part), self.online, part)
        try:  # the optimiser checks its groups before it changes; the networks fit (above)
            self.optimizer.load_state_dict(state["optimizer"])
            self.online.load_state_dict(state["online"])
            self.target.load_state_dict(state["target"])
        except (KeyError, RuntimeError, ValueError, TypeError) as error:
            raise ValueError(f"state does not fit {type(self.online).__name__}: {error}") from None
        self.updates = updates


class ControllerLearner(DQNLearner):
    """Q1 from D1 batches: s, s_next (uint8 stacks), action, reward, done, and goal or mask.

    The goal mask is taken from the batch's `mask` when present, else built from `goal` with
    `mask_builder`; s and s' share it, since the goal stays fixed within an option.
    """

    def __init__(self, config: LearnerConfig, *, n_goals: int, device: torch.device,
                 mask_builder: MaskBuilder | None = None, n_actions: int = N_ACTIONS,
                 frame_stack: int = FRAME_STACK) -> None:
        super().__init__(ControllerQ(n_actions, frame_stack), config, config.controller_lr,
                         device)
        self.n_goals = n_goals
        self.n_actions = n_actions
        self.frame_stack = frame_stack
        self.mask_builder = mask_builder

    def td_batch(self, batch: Mapping[str, np.ndarray]) -> TDBatch:
        where = "controller batch"
        size = _batch_size(batch, "s", where)
        s = _frames(batch, "s", size, self.frame_stack, where)
        s_next = _frames(batch, "s_next", size, self.frame_stack, where)
        if "mask" in batch:
            mask = _mask(batch["mask"], size, f"{where}: 'mask'")
        elif self.mask_builder is None:
            raise BatchError(f"{where}: no 'mask', and no mask builder to make one from 'goal'")
        else:
            goal = _indices(batch, "goal", size, self.n_goals, where)
            mask = _mask(self.mask_builder(goal), size, "the mask builder's output")
        action = _indices(batch, "action", size, self.n_actions, where)
        reward = _values(batch, "reward", size, where)
        done = _flags(batch, "done", size, where)
        discount = (self.gamma * (1.0 - done)).astype(np.float32)
        mask_on_device = _to_device(mask, self.device)
        return TDBatch(inputs=(_to_device(s, self.device), mask_on_device),
                       next_inputs=(_to_device(s_next, self.device), mask_on_device),
                       chosen=_to_device(action, self.device),
                       reward=_to_device(reward, self.device),
                       discount=_to_device(discount, self.device),
                       weights=_weights(batch, size, where, self.device))


class MetaLearner(DQNLearner):
    """Q2 from D2 batches: s0, goal, F, sN (uint8 stacks), terminal, steps (N)."""

    def __init__(self, config: LearnerConfig, *, n_goals: int, device: torch.device,
                 frame_stack: int = FRAME_STACK) -> None:
        super().__init__(MetaQ(n_goals, frame_stack), config, config.meta_lr, device)
        self.n_goals = n_goals
        self.frame_stack = frame_stack
        self.discount_by_steps = config.meta_discount_by_steps
        self.reward_scale = config.meta_reward_scale

    def td_batch(self, batch: Mapping[str, np.ndarray]) -> TDBatch:
        where = "meta batch"
        size = _batch_size(batch, "s0", where)
        s0 = _frames(batch, "s0", size, self.frame_stack, where)
        s_n = _frames(batch, "sN", size, self.frame_stack, where)
        goal = _indices(batch, "goal", size, self.n_goals, where)
        extrinsic = _values(batch, "F", size, where) * np.float32(self.reward_scale)
        terminal = _flags(batch, "terminal", size, where)
        steps = _indices(batch, "steps", size, None, where)
        if (steps < 1).any():
            raise BatchError(f"{where}: 'steps' must be >= 1, got {int(steps.min())}")
        power = steps if self.discount_by_steps else 1
        discount = (np.power(self.gamma, power) * (1.0 - terminal)).astype(np.float32)
        return TDBatch(inputs=(_to_device(s0, self.device),),
                       next_inputs=(_to_device(s_n, self.device),),
                       chosen=_to_device(goal, self.device),
                       reward=_to_device(extrinsic, self.device),
                       discount=_to_device(discount, self.device),
                       weights=_weights(batch, size, where, self.device))


def _check_module_state(state: Any, module: nn.Module, part: str) -> None:
    expected = module.state_dict()
    if not isinstance(state, Mapping) or list(state) != list(expected):
        raise ValueError(f"state's {part!r} network does not have the tensors of "
                         f"{type(module).__name__}")
    for name, tensor in expected.items():
        if not isinstance(state[name], torch.Tensor) or state[name].shape != tensor.shape:
            shape = getattr(state[name], "shape", None)
            raise ValueError(f"state's {part!r} tensor {name!r} has shape "
                             f"{tuple(shape) if shape is not None else None}, "
                             f"{type(module).__name__} needs {tuple(tensor.shape)}")


_TORCH_DTYPES = {np.dtype(np.uint8): torch.uint8, np.dtype(np.int64): torch.int64,
                 np.dtype(np.float32): torch.float32}


def _weights(batch: Mapping[str, np.ndarray], size: int, where: str,
             device: torch.device) -> torch.Tensor | None:
    """Importance weights of a prioritized batch (None for a uniform one)."""
    if "weights" not in batch:
        return None
    weights = _values(batch, "weights", size, where)
    if (weights < 0).any():
        raise BatchError(f"{where}: 'weights' must be >= 0")
    return _to_device(weights, device)


def _to_device(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """A tensor on device; through pinned memory with a non-blocking copy on CUDA."""
    if device.type == "cuda":
        pinned = torch.empty(array.shape, dtype=_TORCH_DTYPES[array.dtype], pin_memory=True)
        pinned.numpy()[...] = array
        return pinned.to(device, non_blocking=True)
    # Arrays decoded from the wire are read-only views, which torch must not share.
    return torch.from_numpy(np.require(array, requirements=("C", "W")))


def _get(batch: Mapping[str, np.ndarray], key: str, where: str) -> np.ndarray:
    if key not in batch:
        raise BatchError(f"{where}: missing {key!r} (has {', '.join(sorted(batch)) or 'nothing'})")
    array = batch[key]
    if not isinstance(array, np.ndarray):
        raise BatchError(f"{where}: {key!r} must be a numpy array, got {type(array).__name__}")
    return array


def _batch_size(batch: Mapping[str, np.ndarray], key: str, where: str) -> int:
    array = _get(batch, key, where)
    if array.ndim == 0 or array.shape[0] < 1:
        raise BatchError(f"{where}: {key!r} holds no transitions (shape {array.shape})")
    return int(array.shape[0])


def _frames(batch: Mapping[str, np.ndarray], key: str, size: int, stack: int,
            where: str) -> np.ndarray:
    array = _get(batch, key, where)
    expected = (size, stack, FRAME_SIZE, FRAME_SIZE)
    if array.dtype != np.uint8 or array.shape != expected:
        raise BatchError(f"{where}: {key!r} must be uint8 {expected}, got {array.dtype} "
                         f"{array.shape}")
    return array


def _mask(array: Any, size: int, what: str) -> np.ndarray:
    expected = (size, FRAME_SIZE, FRAME_SIZE)
    if not isinstance(array, np.ndarray) or array.dtype != np.uint8 or array.shape != expected:
        got = f"{array.dtype} {array.shape}" if isinstance(array, np.ndarray) else type(array)
        raise BatchError(f"{what} must be uint8 {expected}, got {got}")
    if array.max() > 1:
        raise BatchError(f"{what} must hold only 0 and 1, found {int(array.max())}")
    return array


def _column(batch: Mapping[str, np.ndarray], key: str, size: int, where: str) -> np.ndarray:
    array = _get(batch, key, where)
    if array.shape != (size,):
        raise BatchError(f"{where}: {key!r} must have shape ({size},), got {array.shape}")
    return array


def _indices(batch: Mapping[str, np.ndarray], key: str, size: int, limit: int | None,
             where: str) -> np.ndarray:
    array = _column(batch, key, size, where)
    if array.dtype.kind not in "iu":
        raise BatchError(f"{where}: {key!r} must be integers, got {array.dtype}")
    if (array < 0).any() or (limit is not None and (array >= limit).any()):
        bound = f"[0, {limit})" if limit is not None else ">= 0"
        raise BatchError(f"{where}: {key!r} must lie in {bound}, got {int(array.min())}.."
                         f"{int(array.max())}")
    return array.astype(np.int64)


def _values(batch: Mapping[str, np.ndarray], key: str, size: int, where: str) -> np.ndarray:
    array = _column(batch, key, size, where)
    if array.dtype.kind not in "iuf":
        raise BatchError(f"{where}: {key!r} must be numbers, got {array.dtype}")
    if not np.isfinite(array).all():
        raise BatchError(f"{where}: {key!r} holds NaN or infinite values")
    return array.astype(np.float32)


def _flags(batch: Mapping[str, np.ndarray], key: str, size: int, where: str) -> np.ndarray:
    array = _column(batch, key, size, where)
    if array.dtype.kind != "b" and (array.dtype.kind not in "iu"
                                    or not ((array == 0) | (array == 1)).all()):
        raise BatchError(f"{where}: {key!r} must be booleans or 0/1, got {array.dtype} with "
                         f"values {np.unique(array)[:5].tolist()}")
    return array.astype(np.float32)
