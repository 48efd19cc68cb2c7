"""A learner resumed from a checkpoint is the learner that stopped; a damaged, foreign or
mismatched checkpoint is refused with CheckpointError instead of being half loaded."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest
import torch

from hdqn.common.config import LearnerConfig, load_config, to_dict
from hdqn.common.domains import make_domain
from hdqn.common.model.checkpoint import (
    SCHEMA_VERSION,
    CheckpointError,
    check_fits,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from hdqn.common.transport.messages import stacks
from hdqn.learner.dqn import ControllerUpdate, MetaUpdate
from tests.conftest import d1_batch, d2_batch

CPU = torch.device("cpu")
GOALS = ["left door", "right door", "middle ladder", "bottom-left ladder",
         "bottom-right ladder", "key"]
CONFIG = LearnerConfig(target_update="soft", target_tau=0.5)
DOMAIN = make_domain(load_config())
ROPE_DOMAIN = make_domain(load_config(None, ["montezuma.include_rope=true"]))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _batches(seed: int = 0):
    rng = np.random.default_rng(seed)
    return d1_batch(rng, 4), d2_batch(rng, 4)


def _learners(seed: int, domain=DOMAIN) -> tuple[ControllerUpdate, MetaUpdate]:
    torch.manual_seed(seed)
    return ControllerUpdate(CONFIG, domain, CPU), MetaUpdate(CONFIG, domain, CPU)


def _trained() -> tuple[ControllerUpdate, MetaUpdate]:
    controller, meta = _learners(seed=0)
    controller_batch, meta_batch = _batches()
    for _ in range(3):  # the soft targets lag behind the online networks
        controller.update(controller_batch)
        meta.update(meta_batch)
    return controller, meta


def _save(directory, controller, meta, keep: int = 3, version: int = 7, **extra):
    arguments = {"counters": {"env_steps": 1234, "param_version": version},
                 "schedule": {"phase": 2, "epsilon": 0.55},
                 "config": to_dict(load_config(profile="test")), "goal_names": GOALS,
                 **extra}
    return save_checkpoint(directory, networks={"controller": controller.state_dict(),
                                                "meta": meta.state_dict()},
                           keep=keep, **arguments)


def _params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def test_a_resumed_learner_has_the_same_networks_counters_and_next_update(tmp_path):
    controller, meta = _trained()
    path = _save(tmp_path, controller, meta)
    state = load_checkpoint(path)
    restored_controller, restored_meta = _learners(seed=1)
    check_fits(state, path, goal_names=GOALS, optimizer="rmsprop",
               networks={"controller": restored_controller.online, "meta": restored_meta.online})
    restored_controller.load_state_dict(state["networks"]["controller"])
    restored_meta.load_state_dict(state["networks"]["meta"])

    assert (restored_controller.updates, restored_meta.updates) == (3, 3)
    assert state["counters"] == {"env_steps": 1234, "param_version": 7}
    assert state["schedule"] == {"phase": 2, "epsilon": 0.55}
    assert state["config"] == to_dict(load_config(profile="test"))
    assert state["goal_names"] == GOALS
    controller_batch, meta_batch = _batches(seed=5)
    frames = torch.from_numpy(stacks(controller_batch.frames, controller_batch.state))
    mask = DOMAIN.goal_masks(frames, torch.from_numpy(controller_batch.goal.astype(np.int64)))
    for original, restored in ((controller, restored_controller), (meta, restored_meta)):
        for network in ("online", "target"):
            inputs = (frames, mask) if original is controller else (frames,)
            with torch.no_grad():
                assert torch.equal(getattr(original, network)(*inputs),
                                   getattr(restored, network)(*inputs))
    # The optimiser state came back too: the next update is the same bit for bit.
    for original, restored, batch in ((controller, restored_controller, controller_batch),
                                      (meta, restored_meta, meta_batch)):
        figures, restored_figures = original.update(batch), restored.update(batch)
        assert np.array_equal(figures.pop("td_errors"), restored_figures.pop("td_errors"))
        assert figures == restored_figures
        for a, b in zip(_params(original.online), _params(restored.online), strict=True):
            assert torch.equal(a, b)


def test_only_the_newest_checkpoints_are_kept_and_the_latest_is_found(tmp_path):
    controller, meta = _learners(seed=0)
    assert latest_checkpoint(tmp_path / "missing") is None
    assert latest_checkpoint(tmp_path) is None
    (tmp_path / ".checkpoint-00000009.pt.1234.partial").write_bytes(b"a save that crashed")
    paths = [_save(tmp_path, controller, meta, keep=2, version=v) for v in range(3)]
    assert sorted(p.name for p in tmp_path.iterdir()) == [p.name for p in paths[1:]]
    assert latest_checkpoint(tmp_path) == paths[-1]
    assert load_checkpoint(latest_checkpoint(tmp_path))["counters"]["param_version"] == 2


def _damaged(tmp_path, damage) -> str:
    controller, meta = _learners(seed=0)
    path = _save(tmp_path, controller, meta)
    data = bytearray(path.read_bytes())
    path.write_bytes(damage(data))
    return path


@pytest.mark.parametrize("damage, fragment", [
    (lambda data: bytes(data[:len(data) // 2]), "not a readable checkpoint"),
    (lambda data: bytes(data[:100]), "not a readable checkpoint"),
    (lambda data: os.urandom(4096), "not a readable checkpoint"),
    (lambda data: bytes(data[:len(data) // 2]) + bytes([data[len(data) // 2] ^ 0xFF])
     + bytes(data[len(data) // 2 + 1:]), "do not match their digest"),
])
def test_a_damaged_file_raises_checkpoint_error(tmp_path, damage, fragment):
    with pytest.raises(CheckpointError, match=fragment):
        load_checkpoint(_damaged(tmp_path, damage))


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_a_file_holding_arbitrary_objects_is_refused_without_running_them(tmp_path,
                                                                          monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "checkpoint-00000001.pt"
    torch.save({"format": "hdqn-learner-checkpoint", "payload": _RunsCode()}, path)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(path)
    assert not (tmp_path / "pwned").exists()


def test_another_schema_version_or_format_is_refused(tmp_path):
    controller, meta = _learners(seed=0)
    payload = torch.load(_save(tmp_path, controller, meta), weights_only=True)
    newer = tmp_path / "newer.pt"
    torch.save({**payload, "schema": SCHEMA_VERSION + 1}, newer)
    with pytest.raises(CheckpointError, match=f"schema version {SCHEMA_VERSION + 1}"):
        load_checkpoint(newer)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not an hdqn learner checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")


def test_a_checkpoint_of_another_goal_set_is_refused(tmp_path):
    controller, meta = _learners(seed=0)
    path = _save(tmp_path, controller, meta)
    with pytest.raises(CheckpointError, match="written for goals"):
        check_fits(load_checkpoint(path), path, goal_names=[*GOALS, "rope"],
                   networks={"controller": controller.online, "meta": meta.online})


def test_a_run_of_another_shape_agent_or_optimiser_is_refused_before_anything_loads(tmp_path):
    controller, meta = _learners(seed=0)
    path = _save(tmp_path, controller, meta)
    state = load_checkpoint(path)
    _, seven_goals = _learners(seed=1, domain=ROPE_DOMAIN)
    networks = {"controller": controller.online, "meta": seven_goals.online}
    with pytest.raises(CheckpointError, match=re.escape("meta network's online state") + ".*"
                       + re.escape("head.weight")):
        check_fits(state, path, goal_names=GOALS, networks=networks)
    with pytest.raises(CheckpointError, match="holds networks"):
        check_fits(state, path, goal_names=GOALS, networks={"q": meta.online})
    with pytest.raises(CheckpointError, match="optimiser 'rmsprop'"):
        check_fits(state, path, goal_names=GOALS, optimizer="adam",
                   networks={"controller": controller.online, "meta": meta.online})


def test_numpy_numbers_in_the_schedule_are_stored_as_plain_numbers(tmp_path):
    controller, meta = _learners(seed=0)
    path = _save(tmp_path, controller, meta,
                 schedule={"phase": np.int64(1), "epsilon": np.float32(0.5)})
    schedule = load_checkpoint(path)["schedule"]
    assert schedule == {"phase": 1, "epsilon": 0.5}
    assert type(schedule["phase"]) is int and type(schedule["epsilon"]) is float


@pytest.mark.parametrize("extra, fragment", [
    ({"counters": {"env_steps": -1}}, "counter 'env_steps' must be a non-negative integer"),
    ({"schedule": {"phase": object()}}, "object cannot go into a checkpoint"),
])
def test_values_that_cannot_be_resumed_from_are_refused_at_save(tmp_path, extra, fragment):
    controller, meta = _learners(seed=0)
    with pytest.raises(ValueError, match=fragment):
        _save(tmp_path, controller, meta, **extra)
    assert latest_checkpoint(tmp_path) is None
