"""The DQN maths of every learner on real networks: targets as the paper writes them, the loss
falling, target networks moving only when they should, DQN's RMSprop step, and a controller
that learns a path."""

from __future__ import annotations

import dataclasses
import itertools
import warnings

import numpy as np
import pytest
import torch

from hdqn.common.config import LearnerConfig, load_config
from hdqn.common.domains import Domain, GoalTable, make_domain
from hdqn.common.model.networks import atari_torso
from hdqn.common.transport.messages import D1Batch, D2Batch, stacks
from hdqn.learner.dqn import (
    ControllerUpdate,
    DQNRMSprop,
    FlatUpdate,
    MetaUpdate,
    td_loss,
    td_targets,
)
from tests.conftest import MONTEZUMA, d1_batch, d2_batch

CPU = torch.device("cpu")
MONTEZUMA_DOMAIN = make_domain(load_config())

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _read_only(batch):
    """The batch as the wire codec delivers it: read-only views over received bytes."""
    fields = {name: np.frombuffer(value.tobytes(), value.dtype).reshape(value.shape)
              for name, value in vars(batch).items()}
    return type(batch)(**fields)


def _controller(config: LearnerConfig | None = None, seed: int = 0,
                domain: Domain = MONTEZUMA_DOMAIN) -> ControllerUpdate:
    torch.manual_seed(seed)
    return ControllerUpdate(config or LearnerConfig(), domain, CPU)


def _meta(config: LearnerConfig | None = None, seed: int = 0) -> MetaUpdate:
    torch.manual_seed(seed)
    return MetaUpdate(config or LearnerConfig(), MONTEZUMA_DOMAIN, CPU)


def _flat(config: LearnerConfig | None = None, seed: int = 0) -> FlatUpdate:
    torch.manual_seed(seed)
    return FlatUpdate(config or LearnerConfig(), MONTEZUMA_DOMAIN, CPU)


def _d1(size: int, seed: int = 0) -> D1Batch:
    rng = np.random.default_rng(seed)
    return d1_batch(rng, size, intrinsic=rng.choice([0.0, 1.0], size).astype(np.float32),
                    extrinsic=rng.choice([0.0, 100.0], size).astype(np.float32))


def _d2(size: int, seed: int = 0) -> D2Batch:
    rng = np.random.default_rng(seed)
    return d2_batch(rng, size,
                    extrinsic_return=rng.choice([0.0, 100.0, 300.0], size).astype(np.float32))


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def _masks(goal: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(MONTEZUMA_DOMAIN.static_goal_masks()[goal])


@pytest.mark.parametrize("make_learner, make_batch", [(_controller, _d1), (_meta, _d2),
                                                      (_flat, _d1)],
                         ids=["controller", "meta", "flat"])
def test_the_loss_falls_on_a_fixed_batch_with_the_default_optimiser(make_learner, make_batch):
    # DQN's RMSprop at ten times the paper's rate: its steps are small where gradients are.
    learner = make_learner(LearnerConfig(target_update="hard", controller_lr=2.5e-3,
                                         meta_lr=2.5e-3))
    batch = _read_only(make_batch(16))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # read-only wire arrays must not upset torch
        losses = [learner.update(batch)["loss"] for _ in range(40)]
    # It falls, and steadily: RMSprop's first steps may overshoot a little, never for long.
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses
    rises = [later - earlier for earlier, later in itertools.pairwise(losses) if later > earlier]
    assert len(rises) <= 4 and all(rise < 0.05 * losses[0] for rise in rises), losses
    assert learner.updates == 40


def test_the_controller_target_is_intrinsic_plus_gamma_max_q_target_unless_done():
    # The controller discounts by its own gamma; the meta-controller's must not leak in.
    learner = _controller(LearnerConfig(meta_gamma=0.5, controller_gamma=0.9))
    batch = _d1(8)
    with torch.no_grad():
        next_q = learner.target(torch.from_numpy(stacks(batch.frames, batch.next_state)),
                                _masks(batch.goal))
    expected = batch.intrinsic + 0.9 * (1 - batch.done) * next_q.max(dim=1).values.numpy()
    got = td_targets(learner.online, learner.target, learner.td_batch(batch), double_dqn=False)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)
    assert np.allclose(got.numpy()[batch.done], batch.intrinsic[batch.done])


@pytest.mark.parametrize("by_steps", [False, True])
def test_the_meta_target_scales_f_discounts_by_gamma_or_gamma_to_n_and_maxes_over_allowed_goals(
        by_steps):
    learner = _meta(LearnerConfig(meta_gamma=0.9, meta_discount_by_steps=by_steps))
    batch = _d2(8)
    with torch.no_grad():
        next_q = learner.target(torch.from_numpy(stacks(batch.frames, batch.end_state)))
    best_next = next_q.masked_fill(~torch.from_numpy(batch.next_goals), -torch.inf).max(
        dim=1).values.numpy()
    discount = 0.9 ** batch.steps if by_steps else 0.9
    scale = MONTEZUMA_DOMAIN.reward_scale
    expected = scale * batch.extrinsic_return + discount * (1 - batch.terminal) * best_next
    got = td_targets(learner.online, learner.target, learner.td_batch(batch), double_dqn=False)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5)
    everything = td_targets(learner.online, learner.target, learner.td_batch(
        D2Batch(**{**vars(batch), "next_goals": np.ones_like(batch.next_goals)})), False)
    assert (everything >= got).all()


def test_flat_dqn_learns_the_scaled_extrinsic_reward_until_the_episode_ends():
    learner = _flat(LearnerConfig(meta_gamma=0.9))
    batch = _d1(8)
    with torch.no_grad():
        next_q = learner.target(torch.from_numpy(stacks(batch.frames, batch.next_state)))
    expected = (MONTEZUMA_DOMAIN.reward_scale * batch.extrinsic
                + 0.9 * (1 - batch.terminal) * next_q.max(dim=1).values.numpy())
    got = td_targets(learner.online, learner.target, learner.td_batch(batch), double_dqn=False)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5)


def test_flat_dqn_n_step_target_bootstraps_after_the_window_at_gamma_to_its_length():
    """y = scale * window_return + gamma**horizon * (1 - window_terminal) * max Q(s_n): the
    window's columns, not the step's own reward and terminal flag."""
    learner = _flat(LearnerConfig(meta_gamma=0.9))
    rng = np.random.default_rng(4)
    batch = d1_batch(rng, 8, horizon=rng.integers(1, 6, 8).astype(np.int32),
                     window_return=rng.standard_normal(8).astype(np.float32),
                     window_terminal=np.arange(8) % 3 == 0, terminal=np.arange(8) % 3 == 1)
    with torch.no_grad():
        next_q = learner.target(torch.from_numpy(stacks(batch.frames, batch.next_state)))
    expected = (MONTEZUMA_DOMAIN.reward_scale * batch.window_return
                + 0.9 ** batch.horizon * (1 - batch.window_terminal)
                * next_q.max(dim=1).values.numpy())
    got = td_targets(learner.online, learner.target, learner.td_batch(batch), double_dqn=False)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5)


def test_double_dqn_evaluates_the_online_argmax_with_the_target_network():
    learner = _meta(LearnerConfig(double_dqn=True))
    learner.target.load_state_dict(_meta(seed=99).online.state_dict())  # one that disagrees
    batch = _d2(32)
    td = learner.td_batch(batch)
    allowed = torch.from_numpy(batch.next_goals)
    with torch.no_grad():
        next_target = learner.target(td.next_inputs[0])
        online_choice = learner.online(td.next_inputs[0]).masked_fill(~allowed, -torch.inf
                                                                      ).argmax(dim=1)
    expected = td.reward + td.discount * next_target[torch.arange(32), online_choice]
    double = td_targets(learner.online, learner.target, td, double_dqn=True)
    plain = td_targets(learner.online, learner.target, td, double_dqn=False)
    torch.testing.assert_close(double, expected)
    assert (double <= plain).all() and (double < plain).any()


def test_a_hard_target_changes_only_when_copied():
    learner, batch = _controller(LearnerConfig(target_update="hard")), _d1(4)
    initial = _params(learner.target)
    for _ in range(3):
        learner.update(batch)
        assert _same(_params(learner.target), initial)
    learner.copy_target()
    assert _same(_params(learner.target), _params(learner.online))
    assert learner.target_copies == 1


def test_the_soft_target_moves_tau_of_the_way_to_the_online_network_each_update():
    learner, batch = _meta(LearnerConfig(target_update="soft", target_tau=0.1)), _d2(4)
    for _ in range(2):
        before = _params(learner.target)
        learner.update(batch)
        for old, new, online in zip(before, _params(learner.target), _params(learner.online),
                                    strict=True):
            torch.testing.assert_close(new, old + 0.1 * (online - old))
        assert not _same(_params(learner.target), before)


def test_one_rmsprop_step_is_dqns_formula_with_epsilon_inside_the_root():
    torch.manual_seed(0)
    weight = torch.nn.Parameter(torch.randn(5))
    start = weight.detach().clone()
    optimizer = DQNRMSprop([weight], lr=0.1, alpha=0.95, eps=0.01)
    gradients = [torch.randn(5), torch.randn(5)]
    square = torch.zeros(5)
    mean = torch.zeros(5)
    expected = start.clone()
    for gradient in gradients:
        weight.grad = gradient.clone()
        optimizer.step()
        square = 0.95 * square + 0.05 * gradient ** 2
        mean = 0.95 * mean + 0.05 * gradient
        expected = expected - 0.1 * gradient / torch.sqrt(square - mean ** 2 + 0.01)
        torch.testing.assert_close(weight.detach(), expected)
    # torch's own centred RMSprop puts epsilon outside the root: a different step.
    other = torch.nn.Parameter(start.clone())
    torch_rms = torch.optim.RMSprop([other], lr=0.1, alpha=0.95, eps=0.01, centered=True)
    other.grad = gradients[0].clone()
    torch_rms.step()
    weight.data.copy_(start)
    fresh = DQNRMSprop([weight], lr=0.1, alpha=0.95, eps=0.01)
    weight.grad = gradients[0].clone()
    fresh.step()
    assert not torch.allclose(weight.detach(), other.detach())


def test_the_optimisers_are_dqns_rmsprop_or_adam():
    rmsprop = _meta().optimizer
    assert isinstance(rmsprop, DQNRMSprop)
    group = rmsprop.param_groups[0]
    assert (group["lr"], group["alpha"], group["eps"]) == (2.5e-4, 0.95, 0.01)
    adam = _meta(LearnerConfig(optimizer="adam", meta_lr=1e-4)).optimizer
    assert isinstance(adam, torch.optim.Adam) and adam.param_groups[0]["lr"] == 1e-4


def test_gradients_are_clipped_to_the_configured_norm():
    learner = _meta(LearnerConfig(grad_clip=1e-3))
    stats = learner.update(_d2(8))
    clipped = torch.linalg.vector_norm(
        torch.stack([torch.linalg.vector_norm(p.grad) for p in learner.online.parameters()]))
    assert stats["grad_norm"] > 1e-3
    assert clipped.item() == pytest.approx(1e-3, rel=1e-3)


def test_a_diverging_update_raises_before_it_reaches_the_parameters():
    learner = _meta(LearnerConfig(huber_delta=0.0))
    before = _params(learner.online)
    batch = D2Batch(**{**vars(_d2(4)), "extrinsic_return": np.full(4, 3e38, np.float32)})
    with pytest.raises(FloatingPointError, match="non-finite loss"):
        learner.update(batch)
    assert learner.updates == 0 and _same(_params(learner.online), before)


# A hand-built D1: the agent's square sits at one of five places along a corridor. Goal 0 is
# the right end, goal 1 the left end. Moving towards the goal (RIGHT, resp. LEFT) is the one
# deterministic path; it pays 1 on arrival. Every other action ends the option with nothing.
RIGHT, LEFT = 3, 4
PLACES = 5
GOALS = {0: (PLACES - 1, RIGHT, +1), 1: (0, LEFT, -1)}


def _corridor_frame(place: int) -> np.ndarray:
    frame = np.zeros((84, 84), dtype=np.uint8)
    column = 4 + 19 * place
    frame[38:46, column:column + 8] = 255
    return frame


class Corridor(Domain):
    """Montezuma's frames and network, with the corridor's two ends as goals."""

    name, pixel_scale, hidden, events = "corridor", 1 / 255, 512, ()
    goal_names = ("right_end", "left_end")
    shapes = MONTEZUMA
    reward_scale, max_option_steps = 1.0, 0

    def __init__(self) -> None:
        masks = np.zeros((2, 84, 84), dtype=np.uint8)
        for goal, (end, _, _) in GOALS.items():
            column = 4 + 19 * end
            masks[goal, 36:48, max(column - 2, 0):column + 10] = 1
        self.masks = GoalTable(masks)

    def torso(self, in_channels):
        return atari_torso(in_channels)

    def goal_masks(self, state, goals):
        return self.masks(goals)

    def make_env(self, seed=None):
        raise NotImplementedError("only the learner's side of the corridor is built")

    make_critic = render = goal_box = make_env


def _corridor_d1() -> D1Batch:
    rows = []
    for goal, (end, toward, step) in GOALS.items():
        for place in range(1, PLACES - 1):
            arrive = place + step
            # The path is walked often; each wrong action is tried once.
            rows += [(place, goal, toward, float(arrive == end), arrive == end, arrive)] * 17
            rows += [(place, goal, action, 0.0, True, place) for action in range(18)
                     if action != toward]
    place, goal, action, reward, done, place_next = (np.array(c) for c in zip(*rows, strict=True))
    n = len(action)
    frames = np.stack([_corridor_frame(p) for p in range(PLACES)])
    return D1Batch(frames=frames, state=np.repeat(place[:, None], 4, 1).astype(np.int32),
                   next_state=np.repeat(place_next[:, None], 4, 1).astype(np.int32),
                   action=action.astype(np.uint8), goal=goal.astype(np.uint8),
                   intrinsic=reward.astype(np.float32), extrinsic=np.zeros(n, np.float32),
                   goal_reached=done, terminal=np.zeros(n, bool), horizon=np.ones(n, np.int32),
                   window_return=np.zeros(n, np.float32), window_terminal=np.zeros(n, bool),
                   indices=np.arange(n, dtype=np.int64), weights=np.ones(n, np.float32))


def _rows(batch: D1Batch, rows: np.ndarray) -> D1Batch:
    return D1Batch(**{name: value if name == "frames" else value[rows]
                      for name, value in vars(batch).items()})


@pytest.mark.slow
def test_a_controller_trained_on_one_deterministic_path_prefers_its_action_for_each_goal():
    d1 = _corridor_d1()
    config = LearnerConfig(optimizer="adam", controller_lr=1e-3, target_tau=0.1)
    learner = _controller(config, domain=Corridor())
    rng = np.random.default_rng(0)
    for _ in range(150):
        learner.update(_rows(d1, rng.integers(0, len(d1), 16)))
    places = np.arange(1, PLACES - 1)
    state = torch.from_numpy(np.stack([np.stack([_corridor_frame(p)] * 4) for p in places]))
    for goal, (_, toward, _) in GOALS.items():
        with torch.no_grad():
            q = learner.online(state, learner.domain.goal_masks(state, torch.full((3,), goal)))
        others = torch.cat([q[:, :toward], q[:, toward + 1:]], dim=1).max(dim=1).values
        assert (q.argmax(dim=1) == toward).all(), (goal, q)
        assert (q[:, toward] - others > 0.2).all(), (goal, q[:, toward], others)


def test_importance_weights_scale_each_items_loss_and_td_errors_come_back():
    q = torch.tensor([1.0, 2.0, 3.0])
    y = torch.tensor([1.5, 2.0, 0.0])
    weights = torch.tensor([2.0, 1.0, 0.0])
    per_item = torch.nn.functional.huber_loss(q, y, delta=1.0, reduction="none")
    assert td_loss(q, y, 1.0, weights).item() == pytest.approx((per_item * weights).mean().item())
    assert td_loss(q, y, 1.0).item() == pytest.approx(per_item.mean().item())
    figures = _meta().update(_d2(4))
    assert figures["td_errors"].shape == (4,) and (figures["td_errors"] >= 0).all()


@pytest.mark.parametrize("make_learner, make_batch", [(_controller, _d1), (_meta, _d2),
                                                      (_flat, _d1)],
                         ids=["controller", "meta", "flat"])
def test_importance_weights_reach_the_loss(make_learner, make_batch):
    """Prioritized replay's weights scale each item's share of the loss: doubled, the loss
    doubles; zero, nothing moves. A learner that ignored them would pass unit-weight tests."""
    batch = make_batch(8)

    def with_weights(weights: np.ndarray):
        return dataclasses.replace(batch, weights=weights.astype(np.float32))

    unit = make_learner().update(with_weights(np.ones(8)))["loss"]
    doubled = make_learner().update(with_weights(np.full(8, 2.0)))["loss"]
    assert doubled == pytest.approx(2 * unit, rel=1e-5)
    learner = make_learner()
    before = _params(learner.online)
    learner.update(with_weights(np.zeros(8)))
    assert _same(before, _params(learner.online))
    learner.update(with_weights(np.ones(8)))
    assert not _same(before, _params(learner.online))
