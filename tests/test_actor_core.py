"""The actor's cores without Zenoh: what it holds while no replay server is alive, and which
parameters it applies."""

from __future__ import annotations

import threading
import time

import numpy as np

from hdqn.actors.follower import ParameterFollower
from hdqn.actors.outbox import Outbox
from hdqn.common.transport.messages import Params, Sender

LEARNER = Sender("default", "learner", "0")


def params(version: int) -> Params:
    return Params(LEARNER, version, {"q.w": np.zeros(1, np.float32)}, 1.0, 1, 0, 0)


def test_data_goes_out_while_a_replay_server_is_alive_and_is_held_while_none_is():
    sent = []
    outbox = Outbox(lambda table, payload: sent.append((table, payload)), threading.Event(), 3)
    outbox.replay_changed("0", True)
    outbox.publish("d1", b"a")
    assert sent == [("d1", b"a")] and outbox.held == 0
    outbox.replay_changed("0", False)
    outbox.publish("d2", b"b")
    outbox.publish("d1", b"c")
    assert outbox.held == 2 and len(sent) == 1
    outbox.replay_changed("0", True)
    outbox.publish("d1", b"d")  # the held ones first, in order
    assert [payload for _, payload in sent] == [b"a", b"b", b"c", b"d"]
    assert outbox.sent == {"d1": 3, "d2": 1}


def test_a_full_outbox_blocks_acting_until_a_replay_server_returns():
    sent, stop = [], threading.Event()
    outbox = Outbox(lambda table, payload: sent.append(payload), stop, 2)
    outbox.publish("d1", b"1")
    outbox.publish("d1", b"2")
    done = threading.Event()

    def act() -> None:
        outbox.publish("d1", b"3")
        done.set()

    threading.Thread(target=act, daemon=True).start()
    assert not done.wait(0.3)  # held: the actor waits
    outbox.replay_changed("0", True)
    assert done.wait(5.0) and sent == [b"1", b"2", b"3"]


def test_a_replay_server_asking_to_hold_pauses_acting_at_once_and_counts_the_time():
    sent, stop = [], threading.Event()
    outbox = Outbox(lambda table, payload: sent.append(payload), stop, 64, paced=True)
    outbox.replay_changed("0", True)
    outbox.probed({"0": True})  # experience runs ahead of the learner: Algorithm 1's cadence
    done = threading.Event()
    threading.Thread(target=lambda: (outbox.publish("d1", b"1"), done.set()), daemon=True).start()
    assert not done.wait(0.3)  # the first message waits: no queue of 64 runs ahead
    assert sent == []
    outbox.probed({"0": False})
    assert done.wait(5.0) and sent == [b"1"]
    assert outbox.held_s >= 0.25 and outbox.no_replay_s == 0 and outbox.silent_s == 0


def test_a_replay_server_alive_but_silent_is_unreachable_and_data_waits_for_its_answer():
    """A partition between hosts: the far router keeps the server's token, puts go nowhere."""
    sent, stop = [], threading.Event()
    outbox = Outbox(lambda table, payload: sent.append(payload), stop, 2, silence_s=0.2)
    outbox.replay_changed("0", True)
    outbox.publish("d1", b"1")
    assert outbox.probed({"0": False}) == ([], [])  # its last answer
    assert outbox.probed({}) == ([], [])  # one round unanswered, not yet silent for 0.2 s
    outbox.publish("d1", b"2")  # unpaced: a missed round holds nothing
    time.sleep(0.25)
    assert outbox.probed({}) == ([], ["0"])
    assert outbox.probed({}) == ([], [])  # one transition, however many rounds
    assert outbox.went_unreachable == 1 and outbox.unreachable == {"0"}
    outbox.publish("d1", b"3")
    outbox.publish("d2", b"4")
    assert sent == [b"1", b"2"] and outbox.held == 2
    done = threading.Event()
    threading.Thread(target=lambda: (outbox.publish("d1", b"5"), done.set()), daemon=True).start()
    assert not done.wait(0.3)  # the queue is full: acting waits, dropping nothing
    assert outbox.probed({"0": False}) == (["0"], [])
    assert done.wait(5.0) and sent == [b"1", b"2", b"3", b"4", b"5"] and outbox.held == 0
    assert outbox.silent_s >= 0.25 and outbox.no_replay_s == 0 and outbox.held_s == 0
    assert outbox.sent == {"d1": 4, "d2": 1}
    assert outbox.sent_into_silence == {"d1": 1, "d2": 0}  # b"2", after its last word


def test_a_paced_actor_waits_on_a_server_that_missed_a_round_and_queues_once_it_is_silent():
    """No answer, no permission to run ahead: what a partition costs a paced actor is what it
    sent before the first unanswered round, not the whole silence."""
    sent, stop = [], threading.Event()
    outbox = Outbox(lambda table, payload: sent.append(payload), stop, 8, silence_s=0.3,
                    paced=True)
    outbox.replay_changed("0", True)
    outbox.probed({"0": False})
    outbox.publish("d1", b"1")
    outbox.probed({})
    done = threading.Event()
    threading.Thread(target=lambda: (outbox.publish("d1", b"2"), done.set()), daemon=True).start()
    assert not done.wait(0.2) and sent == [b"1"]  # waiting for an answer
    time.sleep(0.15)
    assert outbox.probed({}) == ([], ["0"])
    assert done.wait(5.0) and sent == [b"1"] and outbox.held == 1  # queued, acting goes on
    assert outbox.probed({"0": True}) == (["0"], [])  # back, and asking to hold: still held
    assert outbox.held == 1 and outbox.holding
    outbox.probed({"0": False})
    outbox.publish("d1", b"3")
    assert sent == [b"1", b"2", b"3"] and outbox.silent_s >= 0.15


def test_a_server_that_left_while_silent_and_rejoins_is_reachable_at_once():
    sent, stop = [], threading.Event()
    outbox = Outbox(lambda table, payload: sent.append(payload), stop, 4, silence_s=0.1)
    outbox.replay_changed("0", True)
    time.sleep(0.15)
    outbox.probed({})
    outbox.publish("d1", b"1")
    outbox.replay_changed("0", False)  # its token went at last (the far router noticed)
    outbox.replay_changed("0", True)  # restarted, or the link mended: a token is an answer
    assert outbox.reachable == {"0"} and outbox.unreachable == set()
    outbox.publish("d1", b"2")
    assert sent == [b"1", b"2"]


def test_a_stop_unblocks_a_full_outbox_and_keeps_the_message_for_flush():
    stop = threading.Event()
    outbox = Outbox(lambda table, payload: None, stop, 1)
    outbox.publish("d1", b"1")
    done = threading.Event()
    threading.Thread(target=lambda: (outbox.publish("d1", b"2"), done.set()), daemon=True).start()
    assert not done.wait(0.2)  # full, and no replay server: it waits
    stop.set()
    assert done.wait(30), "a full outbox's publish did not return on stop"  # dropping nothing
    assert outbox.flush(timeout_s=0.2) == 2  # no replay server came: both left, both counted
    assert outbox.no_replay_s > 0.1


def test_only_newer_versions_are_applied():
    follower = ParameterFollower()
    assert follower.offer(params(3))
    assert not follower.offer(params(2))  # looks old: the actor then checks the live learner
    message = follower.take()
    assert message.version == 3 and follower.take() is None
    follower.applied(message)
    assert not follower.offer(params(3))
    assert follower.take() is None


def test_a_learner_that_rejoins_is_followed_even_with_a_lower_version():
    follower = ParameterFollower()
    follower.applied(params(50))
    follower.learner_joined()
    follower.offer(params(7))
    assert follower.take().version == 7


def test_a_forged_version_ahead_of_the_live_learner_is_dropped_at_the_next_check():
    follower = ParameterFollower()
    follower.applied(params(2**40))  # a forged broadcast got through
    follower.offer(params(12))  # the real learner's: ignored, it looks old
    assert follower.take() is None
    assert follower.check_live(12) == 2**40 and follower.resyncs == 1
    assert follower.offer(params(12))
    assert follower.take().version == 12
    follower.applied(params(12))
    assert follower.check_live(12) is None and follower.resyncs == 1
