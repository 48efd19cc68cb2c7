"""The DQN maths of both learners on real networks: targets as the paper writes them, the loss
falling, target networks moving only when they should, and a controller that learns a path."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from hdqn.common.config import LearnerConfig
from hdqn.learner.dqn import (
    BatchError,
    ControllerLearner,
    DQNLearner,
    MetaLearner,
    td_targets,
)

CPU = torch.device("cpu")
N_GOALS = 6


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _read_only(array: np.ndarray) -> np.ndarray:
    """The array as the wire codec delivers it: a read-only view over received bytes."""
    return np.frombuffer(array.tobytes(), dtype=array.dtype).reshape(array.shape)


def _masks(goal_ids: np.ndarray) -> np.ndarray:
    """One 8x8 box per goal along the top of the screen, as a mask builder would draw it."""
    masks = np.zeros((len(goal_ids), 84, 84), dtype=np.uint8)
    for row, goal in enumerate(goal_ids):
        masks[row, 4:12, 4 + 12 * goal:12 + 12 * goal] = 1
    return masks


def _controller_batch(size: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"s": rng.integers(0, 256, (size, 4, 84, 84), dtype=np.uint8),
            "s_next": rng.integers(0, 256, (size, 4, 84, 84), dtype=np.uint8),
            "goal": rng.integers(0, N_GOALS, size), "action": rng.integers(0, 18, size),
            "reward": rng.choice([0.0, 1.0], size).astype(np.float32),
            "done": rng.random(size) < 0.3}


def _meta_batch(size: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"s0": rng.integers(0, 256, (size, 4, 84, 84), dtype=np.uint8),
            "sN": rng.integers(0, 256, (size, 4, 84, 84), dtype=np.uint8),
            "goal": rng.integers(0, N_GOALS, size),
            "F": rng.choice([0.0, 1.0, 3.0], size).astype(np.float32),
            "terminal": (rng.random(size) < 0.3).astype(np.uint8),
            "steps": rng.integers(1, 40, size)}


def _controller(config: LearnerConfig | None = None, seed: int = 0) -> ControllerLearner:
    torch.manual_seed(seed)
    return ControllerLearner(config or LearnerConfig(), n_goals=N_GOALS, device=CPU,
                             mask_builder=_masks)


def _meta(config: LearnerConfig | None = None, seed: int = 0) -> MetaLearner:
    torch.manual_seed(seed)
    return MetaLearner(config or LearnerConfig(), n_goals=N_GOALS, device=CPU)


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("make_learner, make_batch", [(_controller, _controller_batch),
                                                      (_meta, _meta_batch)],
                         ids=["controller", "meta"])
def test_the_loss_falls_on_a_fixed_batch_with_the_default_optimiser(make_learner, make_batch):
    learner = make_learner(LearnerConfig(target_update_every=1_000_000))
    batch = {key: _read_only(value) for key, value in make_batch(16).items()}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # read-only wire arrays must not upset torch
        losses = [learner.update(batch)["loss"] for _ in range(30)]
    assert losses[-1] < 0.5 * losses[0], losses
    assert learner.updates == 30


def test_the_controller_target_is_r_plus_gamma_max_q_target_unless_done():
    learner = _controller(LearnerConfig(gamma=0.9))
    batch = _controller_batch(8)
    with torch.no_grad():
        next_q = learner.target(torch.from_numpy(batch["s_next"]),
                                torch.from_numpy(_masks(batch["goal"])))
    expected = batch["reward"] + 0.9 * (1 - batch["done"]) * next_q.max(dim=1).values.numpy()
    got = td_targets(learner.online, learner.target, learner.td_batch(batch), double_dqn=False)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6)
    assert np.allclose(got.numpy()[batch["done"]], batch["reward"][batch["done"]])


@pytest.mark.parametrize("by_steps, scale", [(False, 1.0), (True, 1.0), (False, 0.01)])
def test_the_meta_target_discounts_by_gamma_or_by_gamma_to_the_option_length(by_steps, scale):
    learner = _meta(LearnerConfig(gamma=0.9, meta_discount_by_steps=by_steps,
                                  meta_reward_scale=scale))
    batch = _meta_batch(8)
    with torch.no_grad():
        best_next = learner.target(torch.from_numpy(batch["sN"])).max(dim=1).values.numpy()
    discount = 0.9 ** batch["steps"] if by_steps else 0.9
    expected = scale * batch["F"] + discount * (1 - batch["terminal"]) * best_next
    got = td_targets(learner.online, learner.target, learner.td_batch(batch), double_dqn=False)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5)


def test_double_dqn_evaluates_the_online_argmax_with_the_target_network():
    learner = _meta(LearnerConfig(double_dqn=True))
    torch.manual_seed(99)  # a target network that disagrees with the online one
    learner.target.load_state_dict(MetaLearner(LearnerConfig(), n_goals=N_GOALS,
                                               device=CPU).online.state_dict())
    batch = _meta_batch(32)
    td = learner.td_batch(batch)
    with torch.no_grad():
        next_target = learner.target(td.next_inputs[0])
        online_choice = learner.online(td.next_inputs[0]).argmax(dim=1)
    expected = td.reward + td.discount * next_target[torch.arange(32), online_choice]
    double = td_targets(learner.online, learner.target, td, double_dqn=True)
    plain = td_targets(learner.online, learner.target, td, double_dqn=False)
    torch.testing.assert_close(double, expected)
    assert (double <= plain).all() and (double < plain).any()


def test_the_hard_target_changes_only_at_every_copy():
    learner, batch = _controller(LearnerConfig(target_update_every=3)), _controller_batch(4)
    initial = _params(learner.target)
    for _ in range(2):
        learner.update(batch)
        assert _same(_params(learner.target), initial)
        assert not _same(_params(learner.online), initial)
    learner.update(batch)
    copied = _params(learner.target)
    assert _same(copied, _params(learner.online)) and not _same(copied, initial)
    for _ in range(2):
        learner.update(batch)
        assert _same(_params(learner.target), copied)
    learner.update(batch)
    assert _same(_params(learner.target), _params(learner.online))


def test_the_soft_target_moves_tau_of_the_way_to_the_online_network_each_update():
    learner, batch = _meta(LearnerConfig(soft_target_tau=0.1)), _meta_batch(4)
    for _ in range(2):
        before = _params(learner.target)
        learner.update(batch)
        for old, new, online in zip(before, _params(learner.target), _params(learner.online),
                                    strict=True):
            torch.testing.assert_close(new, old + 0.1 * (online - old))
        assert not _same(_params(learner.target), before)


def test_a_mask_in_the_batch_and_one_built_from_goal_ids_give_the_same_update():
    batch = _controller_batch(4)
    with_goals = _controller()
    with_mask = ControllerLearner(LearnerConfig(), n_goals=N_GOALS, device=CPU)
    with_mask.online.load_state_dict(with_goals.online.state_dict())
    with_mask.target.load_state_dict(with_goals.target.state_dict())
    with_goals.update(batch)
    with_mask.update({**{k: v for k, v in batch.items() if k != "goal"},
                      "mask": _masks(batch["goal"])})
    assert _same(_params(with_goals.online), _params(with_mask.online))


def test_gradients_are_clipped_to_the_configured_norm():
    learner = _meta(LearnerConfig(grad_clip=1e-3))
    stats = learner.update(_meta_batch(8))
    clipped = torch.linalg.vector_norm(
        torch.stack([torch.linalg.vector_norm(p.grad) for p in learner.online.parameters()]))
    assert stats["grad_norm"] > 1e-3
    assert clipped.item() == pytest.approx(1e-3, rel=1e-3)


def test_a_diverging_update_raises_before_it_reaches_the_parameters():
    learner = _meta(LearnerConfig(huber_delta=0.0))
    before = _params(learner.online)
    batch = {**_meta_batch(4), "F": np.full(4, 3e38, np.float32)}
    with pytest.raises(FloatingPointError, match="non-finite loss"):
        learner.update(batch)
    assert learner.updates == 0 and _same(_params(learner.online), before)


def test_the_optimisers_are_dqns_centred_rmsprop_or_adam():
    rmsprop = _meta().optimizer
    assert isinstance(rmsprop, torch.optim.RMSprop)
    group = rmsprop.param_groups[0]
    assert (group["lr"], group["alpha"], group["eps"], group["centered"]) == (
        2.5e-4, 0.95, 0.01, True)
    adam = _meta(LearnerConfig(optimizer="adam", meta_lr=1e-4)).optimizer
    assert isinstance(adam, torch.optim.Adam) and adam.param_groups[0]["lr"] == 1e-4


def _without(batch: dict, key: str) -> dict:
    return {k: v for k, v in batch.items() if k != key}


@pytest.mark.parametrize("make_learner, change, fragment", [
    (_controller, lambda b: _without(b, "s_next"), "missing 's_next'"),
    (_controller, lambda b: {**b, "s": b["s"].astype(np.float32)}, "'s' must be uint8"),
    (_controller, lambda b: {**b, "s": b["s"][:, :3]}, "'s' must be uint8"),
    (_controller, lambda b: {**b, "action": np.full(4, 18)}, "'action' must lie in \\[0, 18\\)"),
    (_controller, lambda b: {**b, "goal": np.full(4, N_GOALS)}, "'goal' must lie in \\[0, 6\\)"),
    (_controller, lambda b: {**b, "action": np.zeros(3, np.int64)}, "'action' must have shape"),
    (_controller, lambda b: {**b, "action": np.zeros(4)}, "'action' must be integers"),
    (_controller, lambda b: {**b, "reward": np.full(4, np.nan)}, "'reward' holds NaN"),
    (_controller, lambda b: {**b, "done": np.full(4, 2)}, "'done' must be booleans or 0/1"),
    (_controller, lambda b: {**_without(b, "goal"), "mask": np.full((4, 84, 84), 2, np.uint8)},
     "'mask' must hold only 0 and 1"),
    (_controller, lambda b: {**b, "reward": [0.0] * 4}, "'reward' must be a numpy array"),
    (_meta, lambda b: {**b, "steps": np.zeros(4, np.int64)}, "'steps' must be >= 1"),
    (_meta, lambda b: {**b, "terminal": np.full(4, -1)}, "'terminal' must be booleans or 0/1"),
    (_meta, lambda b: _without(b, "F"), "missing 'F'"),
])
def test_a_malformed_batch_is_refused_with_the_key_named_and_nothing_learned(make_learner,
                                                                            change, fragment):
    learner: DQNLearner = make_learner()
    batch = (_controller_batch if make_learner is _controller else _meta_batch)(4)
    before = _params(learner.online)
    with pytest.raises(BatchError, match=fragment):
        learner.update(change(batch))
    assert learner.updates == 0 and _same(_params(learner.online), before)


def test_a_controller_without_mask_builder_needs_masks_in_its_batches():
    learner = ControllerLearner(LearnerConfig(), n_goals=N_GOALS, device=CPU)
    with pytest.raises(BatchError, match="no 'mask', and no mask builder"):
        learner.update(_controller_batch(4))


# A hand-built D1: the agent's square sits at one of five places along a corridor. Goal 0 is
# the right end, goal 1 the left end. Moving towards the goal (RIGHT, resp. LEFT) is the one
# deterministic path; it pays 1 on arrival. Every other action ends the option with nothing.
RIGHT, LEFT = 3, 4
PLACES = 5
GOALS = {0: (PLACES - 1, RIGHT, +1), 1: (0, LEFT, -1)}


def _corridor_frame(place: int) -> np.ndarray:
    frame = np.zeros((4, 84, 84), dtype=np.uint8)
    column = 4 + 19 * place
    frame[:, 38:46, column:column + 8] = 255
    return frame


def _corridor_masks(goal_ids: np.ndarray) -> np.ndarray:
    masks = np.zeros((len(goal_ids), 84, 84), dtype=np.uint8)
    for row, goal in enumerate(goal_ids):
        column = 4 + 19 * GOALS[int(goal)][0]
        masks[row, 36:48, max(column - 2, 0):column + 10] = 1
    return masks


def _corridor_d1() -> dict[str, np.ndarray]:
    rows = []
    for goal, (end, toward, step) in GOALS.items():
        for place in range(1, PLACES - 1):
            arrive = place + step
            # The path is walked often; each wrong action is tried once.
            rows += [(place, goal, toward, float(arrive == end), arrive == end, arrive)] * 17
            rows += [(place, goal, action, 0.0, True, place) for action in range(18)
                     if action != toward]
    place, goal, action, reward, done, place_next = (np.array(c) for c in zip(*rows, strict=True))
    frames = np.stack([_corridor_frame(p) for p in range(PLACES)])
    return {"s": frames[place], "s_next": frames[place_next], "goal": goal, "action": action,
            "reward": reward.astype(np.float32), "done": done}


@pytest.mark.slow
def test_a_controller_trained_on_one_deterministic_path_prefers_its_action_for_each_goal():
    d1 = _corridor_d1()
    torch.manual_seed(0)
    config = LearnerConfig(optimizer="adam", controller_lr=1e-3, target_update_every=10)
    learner = ControllerLearner(config, n_goals=2, device=CPU, mask_builder=_corridor_masks)
    rng = np.random.default_rng(0)
    for _ in range(150):
        rows = rng.integers(0, len(d1["action"]), 16)
        learner.update({key: value[rows] for key, value in d1.items()})
    places = np.arange(1, PLACES - 1)
    frames = torch.from_numpy(np.stack([_corridor_frame(p) for p in places]))
    for goal, (_, toward, _) in GOALS.items():
        with torch.no_grad():
            q = learner.online(frames, torch.from_numpy(_corridor_masks(np.full(3, goal))))
        others = torch.cat([q[:, :toward], q[:, toward + 1:]], dim=1).max(dim=1).values
        assert (q.argmax(dim=1) == toward).all(), (goal, q)
        assert (q[:, toward] - others > 0.2).all(), (goal, q[:, toward], others)


def test_importance_weights_scale_each_items_loss_and_td_errors_come_back():
    from hdqn.learner.dqn import td_loss

    q = torch.tensor([1.0, 2.0, 3.0])
    y = torch.tensor([1.5, 2.0, 0.0])
    weights = torch.tensor([2.0, 1.0, 0.0])
    per_item = torch.nn.functional.huber_loss(q, y, delta=1.0, reduction="none")
    assert td_loss(q, y, 1.0, weights).item() == pytest.approx((per_item * weights).mean().item())
    assert td_loss(q, y, 1.0).item() == pytest.approx(per_item.mean().item())
