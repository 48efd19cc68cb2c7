"""Every hyper-parameter in one place, with the paper's values as defaults.

A config is a tree of dataclasses. It is built from the defaults, then an optional named
profile, then an optional TOML file, then `--set section.key=value` overrides, in that order.
Each field may carry bounds or choices in its metadata; anything that does not fit is a
`ConfigError` naming the key and what was expected, never a silent coercion.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A config key, type or value that cannot be accepted."""


def _f(default: Any, *, lo: float | None = None, hi: float | None = None,
       choices: tuple[Any, ...] | None = None, doc: str = "") -> Any:
    """A dataclass field with validation metadata (bounds are inclusive)."""
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class RunConfig:
    name: str = _f("default", doc="run name: every Zenoh key lives under hdqn/<name>/")
    run_dir: str = _f("", doc="where checkpoints, snapshots and metrics go; '' means runs/<name>")
    seed: int = _f(0, lo=0)
    domain: str = _f("montezuma", choices=("montezuma", "minigrid"),
                     doc="the game: montezuma (the paper's) or minigrid (DoorKey and friends)")
    agent: str = _f("hdqn", doc="a module of common/agents/: hdqn (meta-controller and "
                    "controller) or dqn (the flat baseline of Fig. 6a)")

    def directory(self) -> Path:
        return Path(self.run_dir) if self.run_dir else Path("runs") / self.name


@dataclass
class ZenohConfig:
    connect: list = _f(["tcp/127.0.0.1:7447"], doc="endpoints to connect to")
    listen: list = _f([], doc="endpoints to listen on")
    config_file: str = _f("", doc="a Zenoh JSON5 config (TLS, access control); '' for none")
    multicast_scouting: bool = _f(False)
    mode: str = _f("client", choices=("client", "peer"),
                   doc="client: all traffic through the router; peer: direct links once found")
    max_message_mib: int = _f(64, lo=1, hi=1024, doc="larger messages are refused on receipt")
    connect_timeout_s: float = _f(10.0, lo=0.0, hi=3600.0, doc="a client waits this long for "
                                  "its router before giving up")
    shared_memory: bool = _f(False, doc="Zenoh's shared memory between the processes of one "
                             "host; Zenoh 1.10 keeps every pool a process received from mapped "
                             "and locked until that process exits, so each restart of a peer "
                             "costs each of the others 17 MiB (a replay server's restart: "
                             "replay.shm_pool_mib) until it exits. Off: sockets")


@dataclass
class MontezumaConfig:
    env_id: str = _f("ALE/MontezumaRevenge-v5")
    frameskip: int = _f(4, lo=1, hi=16)
    repeat_action_probability: float = _f(0.0, lo=0.0, hi=1.0, doc="sticky actions; off")
    frame_stack: int = _f(4, lo=1, hi=8)
    max_episode_steps: int = _f(5000, lo=1)
    end_on_life_loss: bool = _f(True, doc="losing a life ends the episode for learning")
    end_on_room_exit: bool = _f(True, doc="the goals belong to the first room")
    goal_radius_px: float = _f(9.0, lo=0.0, hi=200.0, doc="critic: reached within this distance")
    goal_reward: float = _f(1.0)
    death_penalty: float = _f(-1.0, doc="intrinsic reward when a life is lost")
    step_cost: float = _f(0.0, lo=0.0, hi=1.0, doc="intrinsic reward -step_cost for every step "
                          "that neither reaches the goal nor loses a life (the paper: 0; the "
                          "authors' code: -0.1 a step against +50 and -200)")
    include_rope: bool = _f(False, doc="the rope as a seventh goal")
    template_threshold: float = _f(0.8, lo=0.0, hi=1.0,
                                   doc="static entities: least normalised correlation accepted")
    reward_scale: float = _f(0.01, lo=0.0, doc="the extrinsic reward is learnt times this: "
                             "key 100 and door 300 become 1 and 3 (DQN clipped to 1, losing "
                             "which is worth more; the Huber loss is quadratic below 1)")
    max_option_steps: int = _f(0, lo=0, doc="an option ends unreached after this many steps; "
                               "0: only at the goal or the episode's end (the authors')")


AVAILABILITY = ("present", "reachable", "attainable")


@dataclass
class MinigridConfig:
    env_id: str = _f("MiniGrid-DoorKey-6x6-v0", doc="a task of Farama's minigrid of the "
                     "families DoorKey, Unlock, UnlockPickup, BlockedUnlockPickup, KeyCorridor "
                     "and MultiRoom, every size (default DoorKey-6x6, the largest that learns "
                     "within minutes on 2 cores; the test profile's default: DoorKey-5x5)")
    option_limit_per_side: int = _f(4, lo=0, doc="an option ends unreached after this many "
                                    "times the grid's side in steps; 0: no limit")
    reward_scale: float = _f(1.0, lo=0.0, doc="the extrinsic reward (at most 1) times this")
    hidden: int = _f(256, lo=8, hi=4096, doc="units of each of the network's two hidden layers")
    view: str = _f("grid", choices=("grid", "egocentric"), doc="grid: the grid from above; "
                   "egocentric: the whole grid around the agent, turned to its way (a square "
                   "of side 2 x the grid's side - 1)")
    view_side: int = _f(0, lo=0, hi=255, doc="egocentric view: the square's side in cells, odd, "
                        "cropped about the agent (what lies further is out of sight; a fixed "
                        "input size whatever the grid's); 0: the whole grid")
    available: str = _f("present", choices=AVAILABILITY, doc="which goals the meta-controller "
                        "may choose: present (an object of the goal lies on the grid, a door of "
                        "it is not open) or reachable (present, and the agent can walk to it "
                        "through empty cells and doors it can open, objects in the way: what "
                        "a locked door hides is not available until it is open) or "
                        "attainable (reachable, and one action takes it once faced: a locked "
                        "door while its key is carried; with the drop goal, a key, ball or box "
                        "while nothing is)")
    drop_goal: bool = _f(False, doc="a goal \"drop\": what is carried put down, to be chosen "
                         "while something is (families whose task needs the drop action: a "
                         "prize taken with empty hands becomes two options, not one)")
    step_cost: float = _f(0.0, lo=0.0, hi=1.0, doc="intrinsic reward -step_cost for each step "
                          "that does not reach the goal (the authors' -0.1 a step against +50): "
                          "it widens the gap between a step towards the goal and one wasted")


@dataclass
class ExplorationConfig:
    epsilon_start: float = _f(1.0, lo=0.0, hi=1.0)
    epsilon_end: float = _f(0.1, lo=0.0, hi=1.0)
    phase1_steps: int = _f(2_300_000, lo=0, doc="controller pre-training: epsilon2 held at 1")
    anneal_steps: int = _f(2_000_000, lo=1, doc="phase 2: epsilon2 annealed over these steps")
    epsilon1_mode: str = _f("adaptive", choices=("adaptive", "anneal", "adaptive_annealed"),
                            doc="adaptive: the authors' rule on each goal's success rate; "
                            "anneal: one schedule for all goals; adaptive_annealed: the lower "
                            "of the two, so that a goal not yet reached does not explore at 1 "
                            "for ever")
    epsilon1_anneal_steps: int = _f(2_300_000, lo=1, doc="anneal and adaptive_annealed: "
                                    "epsilon1 reaches epsilon_end after these env steps of the "
                                    "run, all actors together (the learner's count)")
    success_window: int = _f(100, lo=1, doc="adaptive epsilon1: attempts remembered per goal")
    epsilon1_floor: float = _f(0.1, lo=0.0, hi=1.0, doc="adaptive: 1 - min(1 - floor, rate)")
    dqn_anneal_steps: int = _f(1_000_000, lo=1, doc="flat DQN: epsilon annealed over these "
                               "steps (DQN's final exploration frame)")


@dataclass
class ReplayConfig:
    d1_capacity: int = _f(1_000_000, lo=16)
    d2_capacity: int = _f(50_000, lo=16)
    d1_min_size: int = _f(50_000, lo=1, doc="rate limiter MinSize for D1")
    d2_min_size: int = _f(1_000, lo=1, doc="rate limiter MinSize for D2")
    pacing: str = _f("cadence", choices=("cadence", "throughput", "off"),
                     doc="cadence: Algorithm 1's replay ratio holds whatever the machine: each "
                     "table is sampled learner.updates_per_env_step x batch_size times per env "
                     "step, and actors wait while the learner is behind (Reverb's "
                     "SampleToInsertRatio blocks both sides); throughput: actors never wait, "
                     "sampling is only capped at that ratio, so a slower learner samples each "
                     "transition less (hdqn status shows how much less); off: MinSize only, "
                     "the learner samples as fast as it computes")
    insert_slack_env_steps: int = _f(2_000, lo=1, doc="cadence: actors wait while experience "
                                     "runs more than this many env steps ahead of what the "
                                     "samples so far call for; larger keeps a fast learner fed "
                                     "across the actors' reaction time, smaller keeps a short "
                                     "run's measured ratio nearer the configured one")
    error_buffer: float = _f(1_024.0, lo=0.0, doc="samples a table may run ahead of (or behind) "
                             "that ratio; counted from the moment the table is ready")
    sampler: str = _f("uniform", choices=("uniform", "prioritized"))
    priority_alpha: float = _f(0.6, lo=0.0, hi=1.0)
    priority_beta: float = _f(0.4, lo=0.0, hi=1.0)
    snapshot_interval_s: float = _f(300.0, lo=0.0, doc="0 disables periodic snapshots")
    ingest_queue: int = _f(256, lo=1, doc="messages waiting to be inserted, at most")
    ingest_queue_mib: int = _f(256, lo=1, doc="bytes of messages waiting to be inserted, at most")
    max_actors: int = _f(256, lo=1)
    reply_workers: int = _f(2, lo=1, hi=64, doc="threads sampling and answering queries")
    shm_pool_mib: int = _f(256, lo=0, hi=65536, doc="Zenoh shared memory for sample replies "
                           "(a learner on the same host reads them in place of a socket) "
                           "where zenoh.shared_memory is on; 0: plain bytes")
    shared_tables: str = _f("auto", choices=("auto", "shm", "run_dir", "off"),
                            doc="where D1's frames and D2's stacks live, so that a learner on "
                            "this host maps them and is answered indices instead of frames: "
                            "shm: POSIX shared memory (/dev/shm); run_dir: memory-mapped files "
                            "under <run_dir>/replay/tables; auto: shm when the tables fit "
                            "replay.shared_tables_max_mib and /dev/shm's free space, else the "
                            "process's own memory (logged); off: the process's own memory, "
                            "every answer carries its frames")
    shared_tables_max_mib: int = _f(65_536, lo=1, hi=2**24, doc="the most shm or run_dir "
                                    "may take for both tables; more is a config error (auto: "
                                    "the tables stay in the process's memory)")
    shared_tables_margin: float = _f(0.05, lo=0.0, hi=0.5, doc="of a shared table's ring, the "
                                     "share next to be overwritten that same-host answers do "
                                     "not draw from (at least twice a paced learner's lead, at "
                                     "most a quarter), so a learner that gathers an answer's "
                                     "batches later than the draw finds them intact")


@dataclass
class LearnerConfig:
    controller_lr: float = _f(2.5e-4, lo=0.0, hi=1.0)
    meta_lr: float = _f(2.5e-4, lo=0.0, hi=1.0)
    meta_gamma: float = _f(0.99, lo=0.0, hi=1.0, doc="the meta-controller's discount (and flat "
                           "DQN's: both learn the extrinsic reward)")
    controller_gamma: float = _f(0.99, lo=0.0, hi=1.0, doc="the controller's: in a small "
                                 "deterministic world 0.99 makes a step's worth a 1% "
                                 "difference between actions")
    batch_size: int = _f(32, lo=1, hi=4096)
    updates_per_env_step: float = _f(0.25, lo=0.0, doc="one update per 4 env steps per network")
    meta_update_ratio: float = _f(1.0, lo=0.0, hi=1.0, doc="the meta-controller's updates per "
                                  "controller update, still counted in env steps: 1 is "
                                  "Algorithm 1; lower where the meta-controller's problem is "
                                  "small and the learner short of compute, so the controller "
                                  "gets the time (MiniGrid on 2 cores: 0.125, solved twice "
                                  "as fast in wall time)")
    target_update: str = _f("soft", choices=("soft", "hard"),
                            doc="soft: Polyak averaging after every update (the authors'); "
                            "hard: a copy every target_every_env_steps")
    target_tau: float = _f(0.001, lo=0.0, hi=1.0, doc="soft target: the authors' 0.001")
    target_every_env_steps: int = _f(40_000, lo=1, doc="hard target: DQN's 10,000 updates "
                                     "at one update per 4 env steps")
    double_dqn: bool = _f(False)
    optimizer: str = _f("rmsprop", choices=("rmsprop", "adam"))
    rmsprop_alpha: float = _f(0.95, lo=0.0, hi=1.0, doc="RMSprop squared-gradient decay (DQN)")
    rmsprop_eps: float = _f(0.01, lo=0.0, hi=1.0, doc="RMSprop epsilon (DQN); centered RMSprop")
    adam_eps: float = _f(1.5e-4, lo=0.0, hi=1.0, doc="Adam epsilon (Dopamine's Rainbow scale)")
    huber_delta: float = _f(1.0, lo=0.0, doc="Huber loss threshold; 0: the squared error")
    meta_discount_by_steps: bool = _f(False, doc="Q2 target discounted by gamma**N, not gamma")
    n_step: int = _f(1, lo=1, hi=256, doc="flat DQN: the TD target sums the extrinsic "
                     "reward of this many steps from D1 (discounted by meta_gamma; fewer at an "
                     "episode's end) and bootstraps from the state after them; 1: DQN's. "
                     "The controller's target stays 1-step: its goal changes between options")
    pretrain_controller_only: bool = _f(False, doc="phase 1 trains Q1 alone (the paper's "
                                        "controller pre-training); false: Algorithm 1 as "
                                        "written, both networks at every step")
    grad_clip: float = _f(10.0, lo=0.0, doc="0 disables gradient-norm clipping")
    broadcast_every: int = _f(100, lo=1, doc="parameters sent every K updates")
    broadcast_dtype: str = _f("float32", choices=("float32", "float16"))
    checkpoint_every_s: float = _f(300.0, lo=0.0)
    prefetch: int = _f(4, lo=1, hi=64, doc="sample queries in flight, and batches gathered "
                       "ahead of the update that takes them")
    query_transitions: int = _f(2048, lo=1, hi=2**18, doc="on the replay server's host, the "
                                "transitions one sample query asks for, in 1 to 64 batches: "
                                "they share its round trip, decoding and draw; a prefetch "
                                "thread gathers the next batch of an answer once it has "
                                "queued the last, so it holds one batch's frames whatever this is")
    shared_tables: bool = _f(True, doc="on the replay server's host, ask for indices and gather "
                             "the frames from its shared tables (replay.shared_tables); false: "
                             "every answer carries its frames")
    device: str = _f("cpu", choices=("cpu", "cuda", "auto"))
    precision: str = _f("float32", choices=("float32", "bfloat16"),
                        doc="bfloat16: forward passes under autocast (see bench_learner_cuda)")
    channels_last: bool = _f(False, doc="keep convolution weights channels-last")
    torch_threads: int = _f(0, lo=0, hi=256, doc="0: every core of the host for a CPU learner "
                            "whose actors are paced (they wait while it computes), else one")


@dataclass
class ActorConfig:
    envs: int = _f(1, lo=1, hi=256, doc="environments per actor, inference batched")
    env_workers: int = _f(0, lo=0, hi=64, doc="processes that step the environments (ALE "
                          "holds the GIL while it emulates), two halves of the envs pipelined: "
                          "one half steps while the other's actions are inferred; 1 fits two "
                          "cores; 0: the envs step in the actor's process")
    segment_steps: int = _f(100, lo=1, hi=1000, doc="D1 segment length")
    replay_silence_s: float = _f(3.0, lo=0.1, hi=3600.0, doc="a replay server alive by its "
                                 "token that answers no status query for this long is "
                                 "unreachable (a partition: the far router keeps its token) "
                                 "and the actor holds its data as if it had left; what a "
                                 "partition loses grows with it, a false alarm under load "
                                 "only queues")
    device: str = _f("cpu", choices=("cpu", "cuda", "auto"), doc="where the actor's "
                     "networks act (cuda: a GPU on the actor's host)")
    torch_threads: int = _f(1, lo=1, hi=256)


@dataclass
class MdpConfig:
    """The paper's first experiment: all epsilons 1 -> 0.1 over 50,000 steps."""

    seeds: int = _f(10, lo=1, hi=1000)
    episodes: int = _f(20_000, lo=1)
    learning_rate: float = _f(0.01, lo=0.0, hi=1.0, doc="same for both methods and both levels")
    gamma: float = _f(0.99, lo=0.0, hi=1.0)
    epsilon_start: float = _f(1.0, lo=0.0, hi=1.0)
    epsilon_end: float = _f(0.1, lo=0.0, hi=1.0)
    anneal_steps: int = _f(50_000, lo=1)
    eval_window: int = _f(1000, lo=1, doc="episodes averaged for the table")
    workers: int = _f(2, lo=1, hi=64)
    results_dir: str = _f("results/mdp")


@dataclass
class Config:
    run: RunConfig = field(default_factory=RunConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    montezuma: MontezumaConfig = field(default_factory=MontezumaConfig)
    minigrid: MinigridConfig = field(default_factory=MinigridConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    mdp: MdpConfig = field(default_factory=MdpConfig)


# Overrides applied in this order, all before the TOML file and --set: the domain's own defaults
# (the paper's values are Montezuma's), then the profile, then the profile for that domain.
DOMAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "montezuma": {},
    "minigrid": {
        "replay.d1_capacity": 100_000,
        "replay.d2_capacity": 20_000,
        "replay.d1_min_size": 1_000,
        "replay.d2_min_size": 100,
        "exploration.phase1_steps": 20_000,
        "exploration.anneal_steps": 100_000,
        "exploration.epsilon1_mode": "adaptive_annealed",
        "exploration.epsilon1_anneal_steps": 100_000,
        "exploration.dqn_anneal_steps": 100_000,  # flat DQN explores on h-DQN's schedule
        "learner.optimizer": "adam",
        "learner.controller_lr": 5e-4,
        "learner.meta_lr": 5e-4,
        "learner.batch_size": 64,
        "learner.double_dqn": True,
        "learner.controller_gamma": 0.9,
        "learner.target_tau": 0.005,
        "learner.updates_per_env_step": 0.25,
        "learner.meta_update_ratio": 0.125,
        "learner.broadcast_every": 50,
        "learner.checkpoint_every_s": 60.0,
        "actor.segment_steps": 50,
    },
}
PROFILES: dict[str, dict[str, Any]] = {
    "paper": {},
    "test": {
        "replay.d1_capacity": 20_000,
        "replay.d2_capacity": 2_000,
        "replay.d1_min_size": 500,
        "replay.d2_min_size": 20,
        "replay.snapshot_interval_s": 30.0,
        "replay.insert_slack_env_steps": 250,  # a few minutes' run measures near the ratio
        # One thread: where several runs share two cores (the test suite), learners with a
        # thread per core slowed each other ten times over.
        "learner.torch_threads": 1,
        "learner.broadcast_every": 10,
        "learner.checkpoint_every_s": 30.0,
        "learner.prefetch": 2,
        "actor.segment_steps": 50,
    },
}
DOMAIN_PROFILES: dict[tuple[str, str], dict[str, Any]] = {
    ("montezuma", "test"): {
        "exploration.phase1_steps": 2_000,
        "exploration.anneal_steps": 20_000,
    },
    ("minigrid", "test"): {
        # The test profile's default task: a task the user sets (TOML, --set) comes after it.
        "minigrid.env_id": "MiniGrid-DoorKey-5x5-v0",
        "exploration.phase1_steps": 5_000,
        "exploration.anneal_steps": 30_000,
        "exploration.epsilon1_anneal_steps": 30_000,
        "exploration.dqn_anneal_steps": 30_000,
        "learner.broadcast_every": 25,
    },
}


# Keys that were renamed or folded into others: naming one is an error that says what to use.
# A run's saved config (a checkpoint's) is read with the new name where there is one.
RENAMED: dict[str, tuple[str | None, str]] = {
    "replay.rate_limit": (None, "replay.pacing (off: MinSize only; throughput: sampling capped "
                                "at the ratio; cadence, the default: both sides held to it)"),
    "learner.gamma": ("learner.meta_gamma", "learner.meta_gamma (the meta-controller's and "
                                            "flat DQN's discount; the controller's is "
                                            "learner.controller_gamma)"),
}


# minigrid's task families h-DQN plays, by the class each task id is registered with (so a
# family holds every size minigrid registers, and BabyAI's look-alikes are not in it).
MINIGRID_FAMILIES: dict[str, str] = {
    "DoorKey": "minigrid.envs:DoorKeyEnv",
    "Unlock": "minigrid.envs:UnlockEnv",
    "UnlockPickup": "minigrid.envs:UnlockPickupEnv",
    "BlockedUnlockPickup": "minigrid.envs:BlockedUnlockPickupEnv",
    "KeyCorridor": "minigrid.envs:KeyCorridorEnv",
    "MultiRoom": "minigrid.envs:MultiRoomEnv",
}


def minigrid_tasks() -> dict[str, str]:
    """Every task id minigrid registers in a supported family -> the family's name."""
    import gymnasium
    import minigrid

    gymnasium.register_envs(minigrid)
    family_of = {entry: name for name, entry in MINIGRID_FAMILIES.items()}
    return {env_id: family_of[spec.entry_point] for env_id, spec in gymnasium.registry.items()
            if spec.entry_point in family_of}


def minigrid_family(env_id: str) -> str:
    """The family of a supported minigrid task; a ConfigError naming the families otherwise."""
    family = minigrid_tasks().get(env_id)
    if family is None:
        raise ConfigError(f"minigrid.env_id: {env_id!r} is not a supported task; the supported "
                          f"families are {', '.join(MINIGRID_FAMILIES)} (every size minigrid "
                          f"registers, e.g. MiniGrid-KeyCorridorS3R1-v0)")
    return family


def updates_per_env_step(learner: LearnerConfig, table: str) -> float:
    """Updates per env step of the network that learns from `table` (d1 or d2)."""
    ratio = learner.meta_update_ratio if table == "d2" else 1.0
    return learner.updates_per_env_step * ratio


def run_choices(name: str) -> tuple[str, ...]:
    """The values `run.<name>` may take (for the command line's choices)."""
    return next(f for f in dataclasses.fields(RunConfig) if f.name == name).metadata["choices"]


def _is_type(value: Any, annotation: Any) -> bool:
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if annotation is str:
        return isinstance(value, str)
    if annotation is list:
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    raise TypeError(f"unsupported config annotation {annotation!r}")  # pragma: no cover


_TYPE_NAMES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
               list: "a list of strings"}


def _parse_cli_value(text: str, annotation: Any, key: str) -> Any:
    """Turn the text after `--set key=` into the field's type."""
    if annotation is str:
        return text
    if annotation is list:
        return [part.strip() for part in text.split(",") if part.strip()]
    if annotation is bool:
        lowered = text.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{key}: expected a boolean (true/false), got {text!r}")
    try:
        if annotation is int:
            number = float(text.replace("_", ""))
            if not number.is_integer():
                raise ValueError
            return int(number)
        return float(text.replace("_", ""))
    except ValueError:
        raise ConfigError(f"{key}: expected {_TYPE_NAMES[annotation]}, got {text!r}") from None


def _field_map(section: Any) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(section)}


def _annotation(section: Any, name: str) -> Any:
    hints = typing.get_type_hints(type(section))
    annotation = hints[name]
    if isinstance(annotation, types.GenericAlias):  # pragma: no cover
        annotation = typing.get_origin(annotation)
    return annotation


def set_value(config: Config, key: str, value: Any, *, from_text: bool = False) -> None:
    """Set `section.name` on config, validating type, bounds and choices."""
    if key in RENAMED:
        raise ConfigError(f"{key} is no longer a config key: use {RENAMED[key][1]}")
    section_name, _, name = key.partition(".")
    sections = _field_map(config)
    if not name or section_name not in sections:
        raise ConfigError(
            f"unknown config key {key!r}: expected SECTION.NAME with SECTION one of "
            f"{', '.join(sorted(sections))}")
    section = getattr(config, section_name)
    fields = _field_map(section)
    if name not in fields:
        raise ConfigError(
            f"unknown config key {key!r}: {section_name} has {', '.join(sorted(fields))}")
    annotation = _annotation(section, name)
    if from_text:
        value = _parse_cli_value(value, annotation, key)
    if not _is_type(value, annotation):
        raise ConfigError(f"{key}: expected {_TYPE_NAMES[annotation]}, got {value!r}")
    if annotation is float:
        value = float(value)
    meta = fields[name].metadata
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ConfigError(f"{key}: expected one of {', '.join(map(str, meta['choices']))}, "
                          f"got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        bounds = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        raise ConfigError(f"{key}: expected a value in {bounds}, got {value!r}")
    setattr(section, name, value)


def _flatten(table: Mapping[str, Any], prefix: str = "") -> Iterable[tuple[str, Any]]:
    for name, value in table.items():
        key = f"{prefix}{name}"
        if isinstance(value, Mapping):
            if prefix:
                raise ConfigError(f"unknown config key {key!r}: sections do not nest")
            yield from _flatten(value, f"{key}.")
        else:
            if not prefix:
                raise ConfigError(f"config key {key!r} is outside a [section]")
            yield key, value


def check_drop_goal(family: str) -> None:
    """The drop goal only where the family's task has the drop action."""
    from hdqn.common.domains.minigrid.families import FAMILIES

    if not FAMILIES[family].drops:
        dropping = ", ".join(name for name, f in FAMILIES.items() if f.drops)
        raise ConfigError(f"minigrid.drop_goal: the {family} family has no drop action, so no "
                          f"drop goal; the families with one: {dropping}")


def check_view_side(view: str, side: int) -> None:
    """A cropped view's side: odd (the agent at its centre), and only of the egocentric view."""
    if side and (side % 2 == 0 or view != "egocentric"):
        raise ConfigError(f"minigrid.view_side: expected 0 or an odd side with "
                          f"minigrid.view=egocentric, got {side} with minigrid.view={view}")


def check_consistency(config: Config) -> None:
    """Rules that span fields, the agent, which is one of common/agents/'s modules, and a
    MiniGrid run's task, which is one of the supported families'."""
    from hdqn.common import agents

    if config.run.agent not in agents.names():
        raise ConfigError(f"run.agent: expected one of {', '.join(agents.names())}, got "
                          f"{config.run.agent!r}")
    ex = config.exploration
    if ex.epsilon_end > ex.epsilon_start:
        raise ConfigError("exploration.epsilon_end: expected at most exploration.epsilon_start "
                          f"({ex.epsilon_start}), got {ex.epsilon_end}")
    if config.learner.n_step > 1 and agents.agent_named(config.run.agent).hierarchical:
        raise ConfigError(f"learner.n_step: expected 1 for agent {config.run.agent!r} (n-step "
                          f"targets are flat DQN's), got {config.learner.n_step}")
    rp = config.replay
    for table in ("d1", "d2"):
        cap, low = getattr(rp, f"{table}_capacity"), getattr(rp, f"{table}_min_size")
        if low > cap:
            raise ConfigError(f"replay.{table}_min_size: expected at most replay.{table}_capacity "
                              f"({cap}), got {low}")
    if config.run.domain == "minigrid":
        family = minigrid_family(config.minigrid.env_id)
        check_view_side(config.minigrid.view, config.minigrid.view_side)
        if config.minigrid.drop_goal:
            check_drop_goal(family)


def load_config(path: str | Path | None = None, overrides: Iterable[str] = (),
                profile: str = "paper") -> Config:
    """Defaults, the domain's defaults, the profile (and its part for the domain), then the
    TOML file, then `key=value` overrides. The domain is the one the file or the overrides
    choose (`run.domain`)."""
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r}: expected one of {', '.join(PROFILES)}")
    table = {}
    if path is not None:
        try:
            with open(path, "rb") as handle:
                table = tomllib.load(handle)
        except OSError as error:
            raise ConfigError(f"cannot read config file {path}: {error.strerror}") from None
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"config file {path} is not valid TOML: {error}") from None
    overrides = list(overrides)

    def build(domain: str) -> Config:
        config = Config()
        for values in (DOMAIN_DEFAULTS[domain], PROFILES[profile],
                       DOMAIN_PROFILES.get((domain, profile), {})):
            for key, value in values.items():
                set_value(config, key, value)
        for key, value in _flatten(table):
            set_value(config, key, value)
        _set_items(config, overrides)
        return config

    config = build(RunConfig.domain)
    if config.run.domain != RunConfig.domain:
        config = build(config.run.domain)
    check_consistency(config)
    return config


def _set_items(config: Config, overrides: Iterable[str]) -> None:
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected SECTION.NAME=VALUE")
        set_value(config, key.strip(), text.strip(), from_text=True)


def apply_overrides(config: Config, overrides: Iterable[str]) -> None:
    """`--set SECTION.NAME=VALUE` items, in order, then the cross-field rules."""
    _set_items(config, overrides)
    check_consistency(config)


def to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """Plain nested dict (for checkpoints, TOML dumps and the wire)."""
    return dataclasses.asdict(config)


def from_dict(table: Mapping[str, Any]) -> Config:
    """Inverse of `to_dict`, validated like a TOML file; a key saved under an old name (an
    older checkpoint's) is read under its new one, or dropped where none took its place."""
    config = Config()
    for key, value in _flatten(table):
        if key in RENAMED:
            key = RENAMED[key][0]
            if key is None:
                continue
        set_value(config, key, value)
    check_consistency(config)
    return config
