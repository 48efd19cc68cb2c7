"""The actor's fast paths compute what the plain ones do.

`ControllerInference` gives `ControllerQ`'s Q-values (to float rounding), follows every
parameter change, and leaves the controller and its training untouched; the actor plays the very
same game with it. `FramePreprocessor` gives `preprocess`'s frames bit for bit. The environment,
which reads ALE's palette indices instead of its grayscale and RGB screens, sees exactly those
screens. The experience writer, which copies frames into reused buffers, sends each frame once
as the loop saw it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
import torch

from hdqn.actors.experience import ExperienceWriter
from hdqn.actors.policy import make_loop
from hdqn.common.agents.hdqn import HierarchicalQ
from hdqn.common.algo.exploration import AnnealedGoalEpsilon
from hdqn.common.algo.loop import (
    ControllerTransition,
    EpisodeSummary,
    HierarchicalLoop,
    MetaTransition,
)
from hdqn.common.config import Config
from hdqn.common.domains import make_domain
from hdqn.common.domains.montezuma import MontezumaDomain
from hdqn.common.domains.montezuma.detector import (
    AGENT_FACE_RGB,
    PLAY_ROWS,
    SKULL_RGB,
    DetectionError,
    Palette,
)
from hdqn.common.domains.montezuma.env import (
    N_ACTIONS,
    FramePreprocessor,
    make_montezuma_env,
    preprocess,
)
from hdqn.common.model.networks import (
    ControllerInference,
    check_arrays,
    load_arrays,
    to_arrays,
)
from hdqn.common.transport import codec
from hdqn.common.transport.messages import D1Segment, D2Transitions, Sender
from tests.conftest import LIMITS
from tests.test_montezuma import DOOR_ROUTE, expand

# float32 convolutions summed in another order: differences of a few ulps of the values.
ATOL = 1e-5


@pytest.fixture(autouse=True)
def _one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


DOMAIN: MontezumaDomain = make_domain(Config())


def ControllerQ():
    return DOMAIN.controller_network()


def MetaQ():
    return DOMAIN.state_network(DOMAIN.n_goals)


class Masks:
    """The domain's goal masks, by goal id."""

    all = DOMAIN.static_goal_masks()

    def __len__(self) -> int:
        return len(self.all)

    def masks(self, goal_ids: np.ndarray) -> np.ndarray:
        return self.all[goal_ids]


@pytest.fixture(scope="module")
def goals() -> Masks:
    return Masks()


def _frames(batch: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 4, 84, 84), dtype=torch.uint8, generator=generator)


def _plain(controller, masks: Masks, frames: torch.Tensor,
           goal_ids: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        return controller(frames, torch.from_numpy(masks.masks(goal_ids.numpy())))


def _fast(inference: ControllerInference, frames: torch.Tensor,
          goal_ids: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        return inference(frames, goal_ids)


@pytest.mark.parametrize("batch", [1, 8, 13])
def test_q_values_match_the_controller_for_every_goal(goals: Masks, batch: int) -> None:
    torch.manual_seed(batch)
    controller, masks = ControllerQ().eval(), goals
    inference = ControllerInference(controller, masks.all)
    frames = _frames(batch, seed=batch)
    goal_ids = torch.arange(batch, dtype=torch.int64) % len(goals)
    plain, fast = _plain(controller, masks, frames, goal_ids), _fast(inference, frames, goal_ids)
    assert fast.shape == (batch, N_ACTIONS) and fast.dtype == torch.float32
    torch.testing.assert_close(fast, plain, rtol=0, atol=ATOL)
    assert torch.equal(fast.argmax(dim=1), plain.argmax(dim=1))


def test_q_values_follow_every_parameter_load_and_optimiser_step(goals: Masks) -> None:
    masks = goals
    torch.manual_seed(0)
    controller = ControllerQ()
    inference = ControllerInference(controller, masks.all)
    frames, goal_ids = _frames(4), torch.tensor([0, 2, 4, 5])
    before = _fast(inference, frames, goal_ids)

    torch.manual_seed(1)
    arrays = to_arrays(ControllerQ())
    check_arrays(controller, arrays)  # as the actor applies a broadcast
    load_arrays(controller, arrays)
    loaded = _fast(inference, frames, goal_ids)
    assert not torch.allclose(loaded, before)
    torch.testing.assert_close(loaded, _plain(controller, masks, frames, goal_ids), rtol=0,
                               atol=ATOL)

    optimiser = torch.optim.SGD(controller.parameters(), lr=0.1)
    controller(frames, torch.from_numpy(masks.masks(goal_ids.numpy()))).sum().backward()
    optimiser.step()
    trained = _fast(inference, frames, goal_ids)
    assert not torch.allclose(trained, loaded)
    torch.testing.assert_close(trained, _plain(controller, masks, frames, goal_ids), rtol=0,
                               atol=ATOL)


@pytest.mark.parametrize("name", [name for name, _ in ControllerQ().named_parameters()])
def test_q_values_follow_a_change_of_any_single_parameter(goals: Masks, name: str) -> None:
    masks = goals
    torch.manual_seed(3)
    controller = ControllerQ()
    inference = ControllerInference(controller, masks.all)
    frames, goal_ids = _frames(3, seed=5), torch.tensor([1, 3, 5])
    before = _fast(inference, frames, goal_ids)
    with torch.no_grad():
        dict(controller.named_parameters())[name].mul_(1.5)
    after = _fast(inference, frames, goal_ids)
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, _plain(controller, masks, frames, goal_ids), rtol=0,
                               atol=ATOL)


def test_the_controller_loads_and_trains_exactly_as_without_it(goals: Masks) -> None:
    masks = goals
    frames, goal_ids = _frames(6, seed=3), torch.tensor([0, 1, 2, 3, 4, 5])
    mask_batch = torch.from_numpy(masks.masks(goal_ids.numpy()))
    states = []
    for use_fast_path in (False, True):
        torch.manual_seed(7)
        controller = ControllerQ()
        optimiser = torch.optim.RMSprop(controller.parameters(), lr=1e-3)
        inference = ControllerInference(controller, masks.all)
        for _ in range(3):
            if use_fast_path:
                _fast(inference, frames, goal_ids)
            optimiser.zero_grad()
            controller(frames, mask_batch).square().mean().backward()
            optimiser.step()
        states.append(to_arrays(controller))
    plain_state, fast_state = states
    for name, array in plain_state.items():
        assert np.array_equal(array, fast_state[name]), name


def test_it_answers_inside_and_outside_inference_mode_and_for_growing_batches(
        goals: Masks) -> None:
    controller, masks = ControllerQ().eval(), goals
    inference = ControllerInference(controller, masks.all)
    for batch, inference_mode in ((2, True), (2, False), (5, False), (3, True), (9, True)):
        frames, goal_ids = _frames(batch, seed=batch), torch.arange(batch) % len(goals)
        with torch.inference_mode(inference_mode):
            fast = inference(frames, goal_ids)
        torch.testing.assert_close(fast, _plain(controller, masks, frames, goal_ids), rtol=0,
                                   atol=ATOL)


class _PlainHierarchicalQ:
    """The loop's Q-functions through the networks' own forward, as a reference."""

    def __init__(self, controller, meta, masks: Masks) -> None:
        self.controller, self.meta, self.masks = controller, meta, masks

    @torch.inference_mode()
    def goal_values(self, states: Sequence[np.ndarray]) -> np.ndarray:
        return self.meta(torch.from_numpy(np.stack(states))).numpy()

    @torch.inference_mode()
    def action_values(self, states: Sequence[np.ndarray], goal_ids: np.ndarray) -> np.ndarray:
        return self.controller(torch.from_numpy(np.stack(states)),
                               torch.from_numpy(self.masks.masks(goal_ids))).numpy()


class _Recorder:
    def __init__(self) -> None:
        self.steps: list[tuple] = []

    def controller_transition(self, t: ControllerTransition) -> None:
        self.steps.append((t.env_index, t.step, t.goal, t.action, t.intrinsic, t.extrinsic,
                           t.goal_reached, t.terminal, t.next_state.tobytes()))

    def meta_transition(self, t: MetaTransition) -> None:
        self.steps.append(("option", t.env_index, t.goal, t.steps, t.terminal))

    def episode_end(self, summary: EpisodeSummary) -> None:
        self.steps.append(("episode", summary.env_index, summary.steps))


@pytest.mark.slow
def test_the_actor_plays_the_same_game_with_the_fast_path(goals: Masks) -> None:
    torch.manual_seed(11)
    controller, meta = ControllerQ().eval(), MetaQ().eval()
    with torch.no_grad():  # a controller whose greedy action depends on the goal
        controller.torso[0].weight[:, -1] *= 100
    records = []
    for q in (_PlainHierarchicalQ(controller, meta, goals),
              HierarchicalQ(DOMAIN, {"controller": controller, "meta": meta})):
        envs = [DOMAIN.make_env() for _ in range(2)]
        recorder = _Recorder()
        loop = HierarchicalLoop(envs, [DOMAIN.make_critic() for _ in envs],
                                q, DOMAIN.n_goals, N_ACTIONS,
                                epsilon2=lambda _step: 0.5,
                                epsilon1=AnnealedGoalEpsilon(lambda _step: 0.3), sink=recorder,
                                rng=np.random.default_rng(5), seed=5)
        try:
            loop.run(max_steps=600)
        finally:
            for env in envs:
                env.close()
        records.append(recorder.steps)
    plain, fast = records
    assert len(plain) > 600 and any(step[0] == "option" for step in plain)
    assert len({step[3] for step in plain if isinstance(step[0], int)}) > 4  # varied actions
    assert fast == plain


def _screens_of_real_play(steps: int) -> list[np.ndarray]:
    env = make_montezuma_env(Config().montezuma, seed=2)
    rng = np.random.default_rng(2)
    try:
        env.reset()
        screens = [env.ale.getScreenGrayscale()]
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(N_ACTIONS)))
            screens.append(env.ale.getScreenGrayscale())
            if terminated or truncated:
                env.reset()
                screens.append(env.ale.getScreenGrayscale())
        return screens
    finally:
        env.close()


def test_incremental_frames_equal_whole_screen_resizes_on_real_play() -> None:
    screens = _screens_of_real_play(1500)
    preprocessor = FramePreprocessor()
    assert np.array_equal(preprocessor.reset(screens[0]), preprocess(screens[0]))
    for index, screen in enumerate(screens[1:], start=1):
        assert np.array_equal(preprocessor.update(screen), preprocess(screen)), index


def test_incremental_frames_equal_whole_screen_resizes_on_arbitrary_changes() -> None:
    rng = np.random.default_rng(4)
    screen = rng.integers(0, 256, (210, 160), dtype=np.uint8)
    preprocessor = FramePreprocessor()
    preprocessor.reset(screen)
    for index in range(2000):
        screen = screen.copy()
        for _ in range(int(rng.integers(0, 4))):  # 0 to 3 rectangles, any size, any place
            top, left = int(rng.integers(0, 210)), int(rng.integers(0, 160))
            bottom = top + int(rng.integers(1, 211 - top))
            right = left + int(rng.integers(1, 161 - left))
            screen[top:bottom, left:right] = rng.integers(0, 256, (bottom - top, right - left))
        assert np.array_equal(preprocessor.update(screen), preprocess(screen)), index


def test_the_preprocessor_refuses_a_screen_of_another_shape() -> None:
    with pytest.raises(ValueError, match="expected a screen"):
        FramePreprocessor().reset(np.zeros((210, 160, 3), np.uint8))


class _Tee:
    """Records what the loop emits and forwards it to the real writer."""

    def __init__(self, writer: ExperienceWriter) -> None:
        self.writer = writer
        self.transitions: list[ControllerTransition] = []
        self.options: list[MetaTransition] = []

    def controller_transition(self, t: ControllerTransition) -> None:
        self.transitions.append(t)
        self.writer.controller_transition(t)

    def meta_transition(self, t: MetaTransition) -> None:
        self.options.append(t)
        self.writer.meta_transition(t)

    def episode_end(self, summary: EpisodeSummary) -> None:
        self.writer.episode_end(summary)


@pytest.mark.slow
def test_the_writer_sends_each_frame_once_as_the_loop_saw_it(goals: Masks) -> None:
    config = Config()
    config.montezuma.max_episode_steps = 70  # several episodes, segments cut by episode ends
    sent: list[tuple[str, bytes]] = []
    writer = ExperienceWriter(Sender("t", "actor", "a0"), 2, 30,
                              lambda table, payload: sent.append((table, payload)))
    tee = _Tee(writer)
    torch.manual_seed(0)
    loop = make_loop(config, make_domain(config), {"controller": ControllerQ().eval(),
                                                   "meta": MetaQ().eval()}, tee,
                     lambda _step: 1.0, seed=3, n_envs=2,
                     epsilon1=AnnealedGoalEpsilon(lambda _step: 1.0))
    try:
        loop.run(max_steps=400)
    finally:
        for env in loop.envs:
            env.close()
    writer.flush()
    segments = [codec.decode(p, LIMITS, D1Segment) for table, p in sent if table == "d1"]
    batches = [codec.decode(p, LIMITS, D2Transitions) for table, p in sent if table == "d2"]
    assert all(s.n_steps <= 30 for s in segments) and len(segments) > 10
    # Per environment and episode, the frames sent are the newest frame of each state seen.
    expected: dict[tuple[int, int], list[np.ndarray]] = {}
    for t in tee.transitions:
        frames = expected.setdefault((t.env_index, t.episode), [])
        if t.step == 0:
            frames.append(t.state[-1])
        frames.append(t.next_state[-1])
    received: dict[int, list[np.ndarray]] = {}
    for segment in segments:
        frames = received.setdefault(segment.episode, [])
        assert segment.first_step == len(frames) - (1 if frames else 0)
        frames.extend(segment.frames)
    assert sorted(received) == sorted(writer.episode_base + episode for _, episode in expected)
    for (_, episode), want in expected.items():
        assert np.array_equal(np.stack(received[writer.episode_base + episode]), np.stack(want))
    start = np.concatenate([b.start_state for b in batches])
    assert np.array_equal(start, np.stack([o.start_state for o in tee.options]))
    assert np.array_equal(np.concatenate([b.end_state for b in batches]),
                          np.stack([o.end_state for o in tee.options]))
    assert np.array_equal(np.concatenate([b.next_goals for b in batches]),
                          np.stack([o.next_goals for o in tee.options]))


def _centroid(rgb: np.ndarray, colour: tuple[int, int, int]) -> tuple[float, float] | None:
    """The reference: the colour's centroid over the whole play area of an RGB screen."""
    rows, cols = np.nonzero(np.all(rgb[PLAY_ROWS[0]:PLAY_ROWS[1]] == colour, axis=-1))
    return None if rows.size == 0 else (rows.mean() + PLAY_ROWS[0], cols.mean())


def _colours(rgb: np.ndarray) -> set[int]:
    packed = rgb.reshape(-1, 3).astype(np.uint32)
    return set(np.unique(packed[:, 0] << 16 | packed[:, 1] << 8 | packed[:, 2]).tolist())


@pytest.mark.slow
def test_the_environment_sees_exactly_ale_screens_through_palette_indices() -> None:
    """Along the scripted key-and-door route into the next room (new colours there), then in
    random play with deaths and resets."""
    cfg = Config().montezuma
    cfg.end_on_room_exit = False
    env = make_montezuma_env(cfg, seed=6)
    rng = np.random.default_rng(6)

    def check(observation: np.ndarray, info: dict, rgb: np.ndarray, gray: np.ndarray) -> None:
        screen = env.render()
        assert np.array_equal(screen, rgb)
        assert np.array_equal(observation[-1], preprocess(gray))
        face, skull = _centroid(screen, AGENT_FACE_RGB), _centroid(screen, SKULL_RGB)
        if info["agent_visible"]:
            assert info["agent"] == pytest.approx(face, abs=1e-9)
        else:
            assert face is None
        assert (info["skull"] is None) == (skull is None)
        if skull is not None:
            assert info["skull"] == pytest.approx(skull, abs=1e-9)

    try:
        first, info = env.reset()
        first_rgb, first_gray = env.ale.getScreenRGB(), env.ale.getScreenGrayscale()
        check(first, info, first_rgb, first_gray)
        colours = _colours(first_rgb)
        first_colours = len(colours)
        for action in expand(DOOR_ROUTE) + rng.integers(N_ACTIONS, size=400).tolist():
            observation, _, terminated, truncated, info = env.step(int(action))
            rgb = env.ale.getScreenRGB()
            check(observation, info, rgb, env.ale.getScreenGrayscale())
            colours |= _colours(rgb)
            if terminated or truncated:
                observation, info = env.reset()  # restored: ALE shows the old screen until a step
                check(observation, info, first_rgb, first_gray)
    finally:
        env.close()
    assert len(colours) > first_colours  # colours the palette learnt along the way


def test_a_palette_converts_what_it_learnt_and_refuses_two_colours_for_one_index() -> None:
    palette = Palette()
    indices = np.array([[0, 14, 70], [14, 0, 70]], np.uint8)
    gray = np.array([[0, 80, 120], [80, 0, 120]], np.uint8)
    rgb = np.stack([gray, gray // 2, np.full_like(gray, 7)], axis=-1)
    assert not palette.knows(indices)
    palette.learn(indices, gray, rgb)
    assert palette.knows(indices) and not palette.knows(np.array([[0, 16]], np.uint8))
    assert np.array_equal(palette.to_rgb(indices), rgb)
    assert np.array_equal(palette.gray[indices], gray)
    members = palette.members((80, 40, 7))
    assert np.flatnonzero(members).tolist() == [14] and members[14] == 255
    assert not palette.members((0, 0, 0)).any()  # index 0 is (0, 0, 7) here, not black
    assert palette.members((0, 0, 7))[0] == 255
    with pytest.raises(DetectionError, match="two colours"):
        palette.learn(np.array([[16, 16]], np.uint8), np.array([[1, 2]], np.uint8),
                      np.zeros((1, 2, 3), np.uint8))
