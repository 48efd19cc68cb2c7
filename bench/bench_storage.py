"""Replay storage in process: D1/D2 inserts and samples per second against bare numpy copies.

Everything runs in this one process, in alternating rounds, so machine load hits both sides
alike. The limits are the bare memory traffic each operation cannot avoid:

- D1 inserts: `add` of 100-step segments from 4 interleaved actors into a ring that
  wraps, against copying the same frames into a ring with slices.
- D1 samples: `sample(32)` (s and s' stacks rebuilt from the ring, validity checks, step data),
  uniform and prioritized, against gathering 2 x 4 consecutive frames per item of a ring of
  the same size with ready indices.
- D2 samples: `sample(32)` against gathering a start and an end stack per item with ready
  indices.
- Memory: bytes held per stored D1 transition over one 84x84 frame (7056 bytes).

Targets: D1 sampling well over 2,000 batches/s of 32; at most 1.05 bytes ratio.

Run: .venv/bin/python -m bench.bench_storage [--capacity 100000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from hdqn.common.harness.synthetic_messages import transitions
from hdqn.common.transport.messages import D1Segment, Sender
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table

FRAME = (84, 84)
SEGMENT = 100
ACTORS = 4
BATCH = 32
TARGET_BATCHES = 2000.0
TARGET_BYTES_RATIO = 1.05


class Actors:
    """Segments of ACTORS actors, interleaved, episodes of 400 steps, frames from a pool."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.pool = rng.integers(0, 256, (997, *FRAME), dtype=np.uint8)
        self.rng = rng
        self.cursor = 0
        self.state = [[0, 0] for _ in range(ACTORS)]  # episode, next step

    def next_segment(self, actor: int) -> D1Segment:
        episode, step = self.state[actor]
        count = SEGMENT + 1 if step == 0 else SEGMENT
        take = (self.cursor + np.arange(count)) % len(self.pool)
        self.cursor = (self.cursor + count) % len(self.pool)
        end = step + SEGMENT >= 400
        self.state[actor] = [episode + 1, 0] if end else [episode, step + SEGMENT]
        zeros = np.zeros(SEGMENT, np.uint8)
        return D1Segment(sender=Sender("bench", "actor", f"actor{actor}"), episode=episode,
                         first_step=step, frames=self.pool[take], action=zeros, goal=zeros,
                         intrinsic=np.zeros(SEGMENT, np.float32),
                         extrinsic=np.zeros(SEGMENT, np.float32),
                         goal_reached=np.zeros(SEGMENT, bool), terminal=np.zeros(SEGMENT, bool),
                         episode_end=end)


def insert_rate(table: D1Table, actors: Actors, segments: int) -> float:
    """Transitions per second through `add`."""
    batch = [actors.next_segment(i % ACTORS) for i in range(segments)]
    start = time.perf_counter()
    steps = sum(table.add(segment) for segment in batch)
    return steps / (time.perf_counter() - start)


def bare_insert_rate(ring: np.ndarray, actors: Actors, segments: int) -> float:
    batch = [actors.next_segment(i % ACTORS).frames for i in range(segments)]
    start_time = time.perf_counter()
    position = 0
    for frames in batch:
        first = min(len(frames), len(ring) - position)
        ring[position:position + first] = frames[:first]
        ring[:len(frames) - first] = frames[first:]
        position = (position + len(frames)) % len(ring)
    return segments * SEGMENT / (time.perf_counter() - start_time)


def sample_rate(table: D1Table | D2Table, batches: int, rng: np.random.Generator) -> float:
    start = time.perf_counter()
    for _ in range(batches):
        table.sample(BATCH, rng)
    return batches / (time.perf_counter() - start)


def bare_gather_rate(frames: np.ndarray, batches: int, rng: np.random.Generator,
                     consecutive: bool) -> float:
    """Batches per second of gathering two (BATCH, 4) blocks of items with ready indices.

    For D1 the 4 items of a row are consecutive slots shifted by one between the blocks, as a
    stack of one actor's segment is; for D2 they are single stacks drawn independently.
    """
    if consecutive:
        starts = [rng.integers(0, len(frames) - 5, BATCH) for _ in range(batches)]
        ready = [(s[:, None] + np.arange(4), s[:, None] + np.arange(1, 5)) for s in starts]
    else:
        ready = [tuple(rng.integers(0, len(frames), (2, BATCH))) for _ in range(batches)]
    start = time.perf_counter()
    for first, second in ready:
        frames[first]
        frames[second]
    return batches / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=100_000, help="D1 ring slots")
    parser.add_argument("--d2-items", type=int, default=10_000, help="transitions put in D2")
    parser.add_argument("--batches", type=int, default=3000, help="sample batches per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.capacity < 10 * SEGMENT or args.d2_items < 1 or args.batches < 1 or args.rounds < 1:
        parser.error(f"--capacity must be at least {10 * SEGMENT}; the others at least 1")
    rng = np.random.default_rng(args.seed)
    actors = Actors(np.random.default_rng(args.seed))  # one stream of episodes per ring
    prioritized_actors = Actors(np.random.default_rng(args.seed))
    bare_actors = Actors(np.random.default_rng(args.seed))
    uniform = D1Table(args.capacity)
    prioritized = D1Table(args.capacity, sampler="prioritized")
    bare_ring = np.zeros((args.capacity, *FRAME), np.uint8)
    fill = args.capacity // SEGMENT + 5 * ACTORS  # wrap the ring once
    print(f"filling two D1 rings of {args.capacity} and D2 with {args.d2_items} ...")
    insert_rate(uniform, actors, fill)
    insert_rate(prioritized, prioritized_actors, fill)
    bare_insert_rate(bare_ring, bare_actors, fill)
    d2 = D2Table(max(args.d2_items, 16))
    for start in range(0, args.d2_items, 1000):
        n = min(1000, args.d2_items - start)
        stacks = actors.pool[rng.integers(0, len(actors.pool), (n, 4))]
        d2.add(transitions(rng, n, start_state=stacks, end_state=stacks))
    d2_bare = actors.pool[rng.integers(0, len(actors.pool), (len(d2), 4))]  # touched pages

    rows: dict[str, list[float]] = {name: [] for name in (
        "d1 inserts", "bare insert", "d1 uniform", "d1 prioritized", "bare d1 gather",
        "d2 uniform", "bare d2 gather")}
    segments = max(1, args.capacity // SEGMENT // 4)
    for round_index in range(args.rounds):
        rows["d1 inserts"].append(insert_rate(uniform, actors, segments))
        rows["bare insert"].append(bare_insert_rate(bare_ring, bare_actors, segments))
        rows["d1 uniform"].append(sample_rate(uniform, args.batches, rng))
        rows["d1 prioritized"].append(sample_rate(prioritized, args.batches, rng))
        rows["bare d1 gather"].append(bare_gather_rate(bare_ring, args.batches, rng, True))
        rows["d2 uniform"].append(sample_rate(d2, args.batches, rng))
        rows["bare d2 gather"].append(bare_gather_rate(d2_bare, args.batches, rng, False))
        print(f"round {round_index + 1}: " + "  ".join(
            f"{name} {values[-1]:,.0f}" for name, values in rows.items()))

    median = {name: statistics.median(values) for name, values in rows.items()}
    bytes_ratio = uniform.nbytes / args.capacity / (FRAME[0] * FRAME[1])
    bytes_ratio_prioritized = prioritized.nbytes / args.capacity / (FRAME[0] * FRAME[1])
    print(f"\nmedians over {args.rounds} rounds (D1 capacity {args.capacity}, batch {BATCH}):")
    print(f"  D1 inserts      {median['d1 inserts']:>12,.0f} transitions/s   "
          f"bare frame copy {median['bare insert']:>12,.0f}   "
          f"ratio {median['d1 inserts'] / median['bare insert']:.2f}")
    for name in ("d1 uniform", "d1 prioritized"):
        print(f"  {name:<15} {median[name]:>12,.0f} batches/s       "
              f"bare gather     {median['bare d1 gather']:>12,.0f}   "
              f"ratio {median[name] / median['bare d1 gather']:.2f}")
    print(f"  d2 uniform      {median['d2 uniform']:>12,.0f} batches/s       "
          f"bare gather     {median['bare d2 gather']:>12,.0f}   "
          f"ratio {median['d2 uniform'] / median['bare d2 gather']:.2f}")
    print(f"  D1 bytes per stored transition / 7056: uniform {bytes_ratio:.4f}, "
          f"prioritized {bytes_ratio_prioritized:.4f} (target <= {TARGET_BYTES_RATIO})")
    met = (min(median["d1 uniform"], median["d1 prioritized"]) >= TARGET_BATCHES
           and max(bytes_ratio, bytes_ratio_prioritized) <= TARGET_BYTES_RATIO)
    print(f"  targets ({TARGET_BATCHES:,.0f} batches/s, {TARGET_BYTES_RATIO} bytes ratio): "
          f"{'met' if met else 'NOT met'}")
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
