"""The DQN updates of the controller Q1, the meta-controller Q2 and flat DQN, in one place.

    controller:  y = intrinsic + gamma_1 * (1 - done) * max_a' Q1_target(s', a'; g)
    meta:        y = scale * F + gamma_N * (1 - terminal) * max_{g' allowed} Q2_target(s_N, g')
                 gamma_N = gamma (the paper's equation) or gamma**N (meta_discount_by_steps);
                 the max runs over the goals the meta-controller may choose at s_N
    flat DQN:    y = scale * R_n + gamma**n * (1 - terminal_n) * max_a' Q_target(s_n, a')
                 over D1's window of n steps (learner.n_step, fewer at an episode's end):
                 R_n = sum_{m<n} gamma**m extrinsic_m, terminal_n the last step's, s_n after it;
                 n = 1 is DQN's; scale = the domain's reward_scale
    Double DQN:  max_x Q_target(s', x)  becomes  Q_target(s', argmax_x Q_online(s', x))
    loss:        mean Huber_delta(Q_online(s, chosen) - y)  (delta 0: mean squared error)
    target net:  Polyak averaging with tau after every update (the authors'), or a hard copy
                 every `target_every_env_steps` env steps, called by the learner core
    optimiser:   DQN's RMSprop: g = a g + (1-a) grad, g2 = a g2 + (1-a) grad^2,
                 w -= lr * grad / sqrt(g2 - g^2 + eps), eps inside the root; or Adam
    precision:   float32, or the forward passes under bfloat16 autocast (the loss, the
                 gradients' accumulation into float32 weights and the optimiser stay float32)

An `UpdateStep` holds one online network, its target network and its optimiser. Its subclasses
only differ in how a batch (as the codec decoded it, trusted) becomes network inputs, chosen
indices, rewards and discounts; stacks are rebuilt from the batch's frames on the device.
"""

from __future__ import annotations

import abc
import copy
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hdqn.common.agents import Agent
from hdqn.common.config import LearnerConfig
from hdqn.common.domains import Domain
from hdqn.common.transport.messages import D1Batch, D2Batch


@dataclass(frozen=True)
class TDBatch:
    """One minibatch on the learner's device, in the terms of the TD target."""

    inputs: tuple[torch.Tensor, ...]  # the online network's arguments for s
    next_inputs: tuple[torch.Tensor, ...]  # the same for s' (s_N for the meta-controller)
    chosen: torch.Tensor  # int64 (B,): the action, or the goal, taken in s
    reward: torch.Tensor  # float32 (B,)
    discount: torch.Tensor  # float32 (B,): gamma-power times (1 - end)
    weights: torch.Tensor | None = None  # float32 (B,): importance weights (prioritized)
    next_allowed: torch.Tensor | None = None  # bool (B, choices): the max runs over these


def td_targets(online: nn.Module, target: nn.Module, batch: TDBatch,
               double_dqn: bool) -> torch.Tensor:
    """y = reward + discount * value of s' under the target network (no gradient)."""
    with torch.no_grad():
        next_q = target(*batch.next_inputs)
        if batch.next_allowed is not None:
            next_q = next_q.masked_fill(~batch.next_allowed, -torch.inf)
        if double_dqn:
            chooser = online(*batch.next_inputs)
            if batch.next_allowed is not None:
                chooser = chooser.masked_fill(~batch.next_allowed, -torch.inf)
            next_value = next_q.gather(1, chooser.argmax(dim=1, keepdim=True)).squeeze(1)
        else:
            next_value = next_q.max(dim=1).values
        # A terminal s' needs no value (and may allow nothing): its discount is 0.
        next_value = torch.where(batch.discount > 0, next_value, torch.zeros_like(next_value))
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


class DQNRMSprop(torch.optim.Optimizer):
    """RMSprop as DQN (Mnih et al. 2015) and the authors' code have it: centred, the epsilon
    inside the square root, no momentum. torch's centred RMSprop adds epsilon outside the root,
    which makes steps up to 1/sqrt(eps) times larger where gradients are small."""

    def __init__(self, params: Iterable[nn.Parameter], lr: float, alpha: float = 0.95,
                 eps: float = 0.01) -> None:
        super().__init__(params, {"lr": lr, "alpha": alpha, "eps": eps})

    @torch.no_grad()
    def step(self, closure: Any = None) -> None:
        for group in self.param_groups:
            lr, alpha, eps = group["lr"], group["alpha"], group["eps"]
            params = [p for p in group["params"] if p.grad is not None]
            for param in params:
                if not self.state[param]:
                    self.state[param]["square_avg"] = torch.zeros_like(param)
                    self.state[param]["grad_avg"] = torch.zeros_like(param)
            grads = [p.grad for p in params]
            squares = [self.state[p]["square_avg"] for p in params]
            means = [self.state[p]["grad_avg"] for p in params]
            torch._foreach_mul_(squares, alpha)
            torch._foreach_addcmul_(squares, grads, grads, value=1 - alpha)
            torch._foreach_mul_(means, alpha)
            torch._foreach_add_(means, grads, alpha=1 - alpha)
            denominators = torch._foreach_addcmul(squares, means, means, value=-1)
            torch._foreach_add_(denominators, eps)
            torch._foreach_sqrt_(denominators)
            torch._foreach_addcdiv_(params, grads, denominators, value=-lr)


def make_optimizer(parameters: Iterable[nn.Parameter], config: LearnerConfig,
                   lr: float) -> torch.optim.Optimizer:
    """DQN's RMSprop, or Adam, as the config says."""
    if config.optimizer == "rmsprop":
        return DQNRMSprop(parameters, lr=lr, alpha=config.rmsprop_alpha, eps=config.rmsprop_eps)
    return torch.optim.Adam(parameters, lr=lr, eps=config.adam_eps, fused=True)


class UpdateStep(abc.ABC):
    """One Q-function's online network, target network, optimiser and update counter."""

    table: str  # the replay table it learns from

    def __init__(self, online: nn.Module, config: LearnerConfig, lr: float,
                 device: torch.device) -> None:
        self.device = device
        self.online = online.to(device)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer_name = config.optimizer
        self.optimizer = make_optimizer(self.online.parameters(), config, lr)
        self.gamma = config.meta_gamma
        self.double_dqn = config.double_dqn
        self.huber_delta = config.huber_delta
        self.grad_clip = config.grad_clip
        self.soft_tau = config.target_tau if config.target_update == "soft" else 0.0
        self._online_params = list(self.online.parameters())
        self._target_params = list(self.target.parameters())
        self.bfloat16 = config.precision == "bfloat16"
        if config.channels_last:
            self.online.to(memory_format=torch.channels_last)
            self.target.to(memory_format=torch.channels_last)
        self.updates = 0
        self.target_copies = 0

    @abc.abstractmethod
    def td_batch(self, batch: Any) -> TDBatch:
        """The batch on the device, in the terms of the TD target."""

    def update(self, batch: Any) -> dict[str, Any]:
        """One gradient step on a replay batch; returns loss, mean_q, mean_target, grad_norm,
        and td_errors (|y - Q|, numpy (B,)) for the priorities of a prioritized table."""
        return self.update_td(self.td_batch(batch))

    def update_td(self, batch: TDBatch) -> dict[str, Any]:
        """One gradient step on a batch already on the device."""
        with torch.autocast(self.device.type, torch.bfloat16, enabled=self.bfloat16):
            q_chosen = self.online(*batch.inputs).gather(1, batch.chosen.unsqueeze(1)
                                                         ).squeeze(1).float()
            targets = td_targets(self.online, self.target, batch, self.double_dqn).float()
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
        if self.soft_tau > 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._online_params, self.soft_tau)
        return {"loss": loss_value, "mean_q": mean_q, "mean_target": mean_target,
                "grad_norm": norm, "updates": self.updates,
                "td_errors": (targets - q_chosen.detach()).abs().cpu().numpy()}

    def copy_target(self) -> None:
        """The hard refresh: the target network becomes the online one."""
        self.target.load_state_dict(self.online.state_dict())
        self.target_copies += 1

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: both networks, the optimiser and the counter."""
        return {"online": self.online.state_dict(), "target": self.target.state_dict(),
                "optimizer_name": self.optimizer_name, "optimizer": self.optimizer.state_dict(),
                "updates": self.updates}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore `state_dict()` of a checkpoint that `check_fits` accepted."""
        self.optimizer.load_state_dict(state["optimizer"])
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.updates = state["updates"]

    def _tensor(self, array: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
        return to_device(array, self.device, dtype)



class ControllerUpdate(UpdateStep):
    """Q1 from D1 batches: intrinsic reward; the goal's mask from the domain, for s and s'."""

    table = "d1"

    def __init__(self, config: LearnerConfig, domain: Domain, device: torch.device) -> None:
        super().__init__(domain.controller_network(), config, config.controller_lr, device)
        self.domain = domain
        self.gamma = config.controller_gamma

    def td_batch(self, batch: D1Batch) -> TDBatch:
        frames = self._tensor(batch.frames)
        state = frames[self._tensor(batch.state, torch.int64)]
        next_state = frames[self._tensor(batch.next_state, torch.int64)]
        goal = self._tensor(batch.goal, torch.int64)
        discount = (self.gamma * (1.0 - batch.done)).astype(np.float32)
        return TDBatch(inputs=(state, self.domain.goal_masks(state, goal)),
                       next_inputs=(next_state, self.domain.goal_masks(next_state, goal)),
                       chosen=self._tensor(batch.action, torch.int64),
                       reward=self._tensor(batch.intrinsic), discount=self._tensor(discount),
                       weights=self._tensor(batch.weights))


class MetaUpdate(UpdateStep):
    """Q2 from D2 batches: the option's scaled extrinsic return; the max at s_N runs over the
    goals choosable there."""

    table = "d2"

    def __init__(self, config: LearnerConfig, domain: Domain, device: torch.device) -> None:
        super().__init__(domain.state_network(domain.n_goals), config, config.meta_lr, device)
        self.discount_by_steps = config.meta_discount_by_steps
        self.reward_scale = domain.reward_scale

    def td_batch(self, batch: D2Batch) -> TDBatch:
        frames = self._tensor(batch.frames)
        power = batch.steps if self.discount_by_steps else 1
        discount = (np.power(self.gamma, power) * (1.0 - batch.terminal)).astype(np.float32)
        reward = batch.extrinsic_return * np.float32(self.reward_scale)
        return TDBatch(inputs=(frames[self._tensor(batch.start_state, torch.int64)],),
                       next_inputs=(frames[self._tensor(batch.end_state, torch.int64)],),
                       chosen=self._tensor(batch.goal, torch.int64),
                       reward=self._tensor(reward), discount=self._tensor(discount),
                       weights=self._tensor(batch.weights),
                       next_allowed=self._tensor(batch.next_goals))


class FlatUpdate(UpdateStep):
    """Flat DQN (the paper's Figure 6a baseline) from D1 batches: the scaled extrinsic return
    of each step's window, bootstrapping until the episode's end."""

    table = "d1"

    def __init__(self, config: LearnerConfig, domain: Domain, device: torch.device) -> None:
        super().__init__(domain.state_network(domain.shapes.n_actions), config,
                         config.controller_lr, device)
        self.reward_scale = domain.reward_scale

    def td_batch(self, batch: D1Batch) -> TDBatch:
        frames = self._tensor(batch.frames)
        discount = (np.power(self.gamma, batch.horizon) * (1.0 - batch.window_terminal)
                    ).astype(np.float32)
        reward = batch.window_return * np.float32(self.reward_scale)
        return TDBatch(inputs=(frames[self._tensor(batch.state, torch.int64)],),
                       next_inputs=(frames[self._tensor(batch.next_state, torch.int64)],),
                       chosen=self._tensor(batch.action, torch.int64),
                       reward=self._tensor(reward), discount=self._tensor(discount),
                       weights=self._tensor(batch.weights))


_TORCH_DTYPES = {np.dtype(np.uint8): torch.uint8, np.dtype(np.int32): torch.int32,
                 np.dtype(np.int64): torch.int64, np.dtype(np.float32): torch.float32,
                 np.dtype(np.bool_): torch.bool}


def to_device(array: np.ndarray | torch.Tensor, device: torch.device,
              dtype: torch.dtype | None = None) -> torch.Tensor:
    """A tensor on device (optionally converted there); through pinned memory with a
    non-blocking copy on CUDA. A tensor already there (frames the fetcher moved ahead) is used
    as it is."""
    if isinstance(array, torch.Tensor):
        tensor = array.to(device, non_blocking=True)
    elif device.type == "cuda":
        pinned = torch.empty(array.shape, dtype=_TORCH_DTYPES[array.dtype], pin_memory=True)
        pinned.numpy()[...] = array
        tensor = pinned.to(device, non_blocking=True)
    else:
        # Arrays decoded from the wire are read-only views, which torch must not share.
        tensor = torch.from_numpy(np.require(array, requirements=("C", "W")))
    return tensor if dtype is None else tensor.to(dtype)


UPDATES: dict[str, type[UpdateStep]] = {"controller": ControllerUpdate, "meta": MetaUpdate,
                                         "flat": FlatUpdate}


def make_learners(agent: Agent, config: LearnerConfig, domain: Domain,
                  device: torch.device) -> dict[str, UpdateStep]:
    """The update step of each network `agent` trains, by the network's name."""
    return {name: UPDATES[network.update](config, domain, device)
            for name, network in agent.networks.items()}
