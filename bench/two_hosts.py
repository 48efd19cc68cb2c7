"""Two hosts in network namespaces with a bad link between them: what crosses it per parameter
broadcast, and what a partition costs the actors on the far side.

Host A (namespace of its own): a router, the replay server and the learner. Host B: its own
router, connected to A's, and two actors that attach with `--connect` to B's router. A veth
pair joins them, and `tc netem` puts 50 ms of delay and 1% loss on both ends, then a 20 s
partition (100% loss); on a kernel without netem (sch_netem) the link is left as it is, the
partition is both ends down, and the output says so. Facts come from `hdqn status --json`
run inside a namespace and from the veth's own byte counters; traffic stays inside the
namespaces this script creates, and it deletes them (and ends every process it started, by
PID) on every exit path.

Checks (exit 1 when one fails):
- per broadcast, about one copy of the parameters crosses to B (B's router fans it out to
  both actors), not one per actor: bytes sent by A's veth per parameter version, against the
  size of one encoded broadcast;
- `hdqn status` on A lists B's actors;
- during the partition B's actors find the replay server unreachable (alive by the token B's
  router keeps, silent to their status queries for `actor.replay_silence_s`) and hold their
  data; after it they deliver it (held back to 0) and the learner updates again;
- per B actor, what the replay server lacks of the steps it reports sent is at most what it
  published after the server's last answer before the detection (its `d1_sent_into_silence`
  segments of at most `actor.segment_steps` steps), plus the later segments of episodes cut
  there (refused as `d1.inconsistent`) and two segments in flight as the status is read: the
  bound docs/operations.md gives.

Run (as root): .venv/bin/python -m bench.two_hosts [--domain minigrid] [--partition-s 20]
[--pacing cadence|off]
Exit 0: all held; 1: a check failed; 3: namespaces cannot be made here (the reason is said).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hdqn.common.harness.local_processes import Processes

CANNOT = 3
ADDRESS = {"a": "10.231.7.1", "b": "10.231.7.2"}
PORT = 7447
ACTORS = ("b-0", "b-1")
STATUS_TIMEOUT_S = 3.0
IN_FLIGHT_SEGMENTS = 2  # an actor's segments on their way as a status is read
SETTLE_READS = 10


class Hosts:
    """Two namespaces joined by a veth pair, named after this process so that runs side by
    side do not meet; `close` deletes both (their veth ends go with them)."""

    def __init__(self, netem: bool) -> None:
        tag = os.getpid() % 100000
        self.names = {"a": f"hdqn-a-{tag}", "b": f"hdqn-b-{tag}"}
        self.veth = {"a": f"hdqa{tag}", "b": f"hdqb{tag}"}
        self.netem = netem  # without it: no delay or loss, and a partition is the link down
        self.created: list[str] = []

    def make(self) -> None:
        for host, name in self.names.items():
            run(["ip", "netns", "add", name])
            self.created.append(name)
            run(self.inside(host, ["ip", "link", "set", "lo", "up"]))
        run(["ip", "link", "add", self.veth["a"], "netns", self.names["a"], "type", "veth",
             "peer", "name", self.veth["b"], "netns", self.names["b"]])
        for host in ("a", "b"):
            run(self.inside(host, ["ip", "addr", "add", f"{ADDRESS[host]}/24", "dev",
                                   self.veth[host]]))
            run(self.inside(host, ["ip", "link", "set", self.veth[host], "up"]))
            if self.netem:
                run(self.inside(host, ["tc", "qdisc", "add", "dev", self.veth[host], "root",
                                       "netem", "delay", "50ms", "loss", "1%"]))

    def partition(self, cut: bool) -> None:
        """Cut the link both ways (netem: 100% loss; without it, both ends down) or mend it
        (back to 50 ms and 1% loss)."""
        for host in ("a", "b"):
            if self.netem:
                run(self.inside(host, ["tc", "qdisc", "change", "dev", self.veth[host],
                                       "root", "netem", "delay", "50ms", "loss",
                                       "100%" if cut else "1%"]))
            else:
                run(self.inside(host, ["ip", "link", "set", self.veth[host],
                                       "down" if cut else "up"]))

    def tx_bytes(self, host: str) -> int:
        """Bytes the host's veth end has sent (to the other host)."""
        done = run(self.inside(host, ["cat", f"/sys/class/net/{self.veth[host]}/statistics/"
                                             "tx_bytes"]))
        return int(done.stdout)

    def inside(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[host], *argv]

    def on_host(self, host: str, argv: list[str]) -> list[str]:
        """argv run as a process of `host`: in its network namespace and, on B, with a
        /dev/shm of its own, since Zenoh moves large messages between processes that share
        one through shared memory, and then nothing would cross the link."""
        if host == "a":
            return self.inside(host, argv)
        private = 'mount -t tmpfs -o size=512m tmpfs /dev/shm && exec "$@"'
        return self.inside(host, ["unshare", "--mount", "--propagation", "private", "sh",
                                  "-c", private, "sh", *argv])

    def close(self) -> None:
        for name in reversed(self.created):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=30)
        self.created = []


def run(argv: list[str]) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        raise OSError(f"{' '.join(argv)}: {done.stderr.strip() or done.returncode}")
    return done


def why_not_here() -> str | None:
    """Why two namespaces cannot be made on this machine, None when they can."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"no `{tool}` (iproute2) on this machine"
    probe = f"hdqn-probe-{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True,
                          timeout=30)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=30)
    return None


def netem_missing() -> str | None:
    """Why `tc netem` cannot shape a link here (a kernel without sch_netem), None if it can;
    tried on the loopback of a namespace of its own."""
    probe = f"hdqn-netem-{os.getpid()}"
    run(["ip", "netns", "add", probe])
    try:
        tried = subprocess.run(["ip", "netns", "exec", probe, "tc", "qdisc", "add", "dev",
                                "lo", "root", "netem", "delay", "1ms"], capture_output=True,
                               text=True, timeout=30)
        return None if tried.returncode == 0 else tried.stderr.strip() or "tc failed"
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=30)


def broadcast_bytes(domain: str, profile: str) -> int:
    """The bytes of one parameter broadcast of this run's networks, its parts together."""
    import torch

    from hdqn.common.config import load_config
    from hdqn.common.domains import make_domain
    from hdqn.common.transport import codec
    from hdqn.common.transport.messages import Sender
    from hdqn.common.transport.params_parts import split_params
    from hdqn.learner.core import Learner

    config = load_config(None, [f"run.domain={domain}"], profile)
    made = make_domain(config)
    core = Learner(config, made, torch.device("cpu"))
    limits = codec.WireLimits.of_run(made.shapes, config.zenoh.max_message_mib)
    return sum(map(len, split_params(core.params(Sender(config.run.name, "learner", "0")),
                                     limits)))


class TwoHosts:
    def __init__(self, args: argparse.Namespace, hosts: Hosts, root: Path) -> None:
        self.args, self.hosts, self.root = args, hosts, root
        self.processes = Processes()
        self.problems: list[str] = []
        self.results: dict[str, Any] = {}

    def hdqn(self, host: str, *argv: str) -> list[str]:
        return self.hosts.on_host(host, [sys.executable, "-m", "hdqn.common.cli", *argv])

    def shared(self) -> list[str]:
        return ["--profile", self.args.profile, "--domain", self.args.domain, "--run", "two",
                "--set", f"run.run_dir={self.root / 'run'}",
                "--set", f"replay.pacing={self.args.pacing}"]

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        return self.processes.start(argv, self.root / f"{name}.log")

    def end_all(self) -> None:
        self.processes.end_all(timeout_s=60)

    def status(self, host: str) -> dict[str, dict]:
        """`hdqn status --json` run on a host, through that host's router."""
        done = subprocess.run(self.hdqn(host, "status", "--json", *self.shared(), "--connect",
                                        f"tcp/{ADDRESS[host]}:{PORT}", "--timeout",
                                        str(STATUS_TIMEOUT_S)),
                              capture_output=True, text=True, timeout=60)
        if done.returncode != 0:
            return {}
        return json.loads(done.stdout)["status"]

    def wait(self, host: str, what: str, check: Callable[[dict], bool], timeout_s: float
             ) -> dict:
        deadline = time.monotonic() + timeout_s
        status: dict = {}
        while time.monotonic() < deadline:
            status = self.status(host)
            if check(status):
                return status
            time.sleep(1.0)
        raise TimeoutError(f"not within {timeout_s:.0f} s: {what}")

    def run(self) -> None:
        a_endpoint, b_endpoint = (f"tcp/{ADDRESS[h]}:{PORT}" for h in ("a", "b"))
        shared = self.shared()
        self.start("router-a", self.hdqn("a", "router", "--listen", a_endpoint, *shared))
        self.start("router-b", self.hdqn("b", "router", "--listen", b_endpoint, "--connect",
                                         a_endpoint, *shared))
        time.sleep(2.0)  # the routers listen before anyone connects
        self.start("replay", self.hdqn("a", "replay", "--connect", a_endpoint, *shared))
        self.start("learner", self.hdqn("a", "learner", "--connect", a_endpoint, *shared))
        for ident in ACTORS:
            self.start(ident, self.hdqn("b", "actor", "--connect", b_endpoint, "--id", ident,
                                        *shared))
        learning = self.wait("a", "the learner updating on B's data", lambda s: (
            s.get("learner/0", {}).get("updates", 0) > 0
            and all(f"actor/{i}" in s for i in ACTORS)), timeout_s=self.args.start_s)
        self.results["status_on_a_lists"] = sorted(k for k in learning if k.startswith("actor/"))

        # Bytes per broadcast: A's veth sends the parameters once for B's router, not once per
        # actor; everything else it sends over the window counts against the check.
        tx0, v0, t0 = self.hosts.tx_bytes("a"), learning["learner/0"]["param_version"], \
            time.monotonic()
        time.sleep(self.args.window_s)
        later = self.status("a")
        tx1, v1 = self.hosts.tx_bytes("a"), later.get("learner/0", {}).get("param_version", v0)
        elapsed = time.monotonic() - t0
        self.results["actor_steps_per_s"] = {
            i: round((later.get(f"actor/{i}", {}).get("d1_steps_sent", 0)
                      - learning[f"actor/{i}"]["d1_steps_sent"]) / elapsed, 1) for i in ACTORS}
        self.results["actor_param_versions"] = {
            i: [learning[f"actor/{i}"]["param_version"],
                later.get(f"actor/{i}", {}).get("param_version")] for i in ACTORS}
        broadcasts = v1 - v0
        payload = broadcast_bytes(self.args.domain, self.args.profile)
        per_broadcast = (tx1 - tx0) / broadcasts if broadcasts > 0 else float("nan")
        self.results.update(broadcast_payload_bytes=payload, broadcasts=broadcasts,
                            window_s=round(elapsed, 1),
                            veth_bytes_per_broadcast=round(per_broadcast),
                            copies_per_broadcast=round(per_broadcast / payload, 2))
        if not broadcasts or per_broadcast > 1.5 * payload:
            self.problems.append(f"{per_broadcast:.0f} bytes crossed per broadcast of "
                                 f"{payload} (more than one copy, or no broadcast)")

        # The partition: what B's actors hold meanwhile, seen through B's own router.
        self.hosts.partition(True)
        cut = time.monotonic()
        self.results["partition_at"] = datetime.datetime.now().isoformat(" ", "milliseconds")
        held = dict.fromkeys(ACTORS, 0)
        detected: dict[str, float | None] = dict.fromkeys(ACTORS)
        for _ in range(int(self.args.partition_s) + 1):  # each round takes a second or more
            if time.monotonic() - cut >= self.args.partition_s:
                break
            seen = self.status("b")
            for ident in ACTORS:
                actor = seen.get(f"actor/{ident}", {})
                held[ident] = max(held[ident], actor.get("held", 0))
                if detected[ident] is None and actor.get("replays", {}).get("unreachable"):
                    detected[ident] = round(time.monotonic() - cut, 1)
        self.hosts.partition(False)
        healed = time.monotonic()
        self.results["most_held_during_partition"] = held
        self.results["unreachable_seen_after_s"] = detected  # by status rounds of ~3 s
        for ident in ACTORS:
            if not held[ident]:
                self.problems.append(f"{ident} held nothing during the partition")
        updates = self.status("a").get("learner/0", {}).get("updates", 0)
        delivered = self.wait("a", "B's held data delivered and the learner updating", lambda s: (
            all(s.get(f"actor/{i}", {}).get("held", 1) == 0 for i in ACTORS)
            and s.get("learner/0", {}).get("updates", 0) > updates), timeout_s=120)
        self.results["recovered_after_s"] = round(time.monotonic() - healed, 1)
        self.results["partition_s"] = round(healed - cut, 1)
        self.check_delivered(delivered)

    def check_delivered(self, status: dict) -> None:
        """What each of B's actors reports sent against what the replay server holds of it,
        and the loss against its bound: the segments sent into the server's silence, the
        later segments of the episodes they cut (which the server refuses), and the segments
        still in flight as the status is read (a few reads are allowed for those to land)."""
        from hdqn.common.config import load_config

        segment_steps = load_config(None, [f"run.domain={self.args.domain}"],
                                    self.args.profile).actor.segment_steps
        for _ in range(SETTLE_READS):
            losses = self.losses(status, segment_steps)
            if all(loss["lost"] <= loss["bound_steps"] for loss in losses.values()):
                break
            time.sleep(1.0)
            status = self.status("a") or status
        self.results["loss_per_actor"] = losses
        self.results["replay_rejected"] = status.get("replay/0", {}).get("rejected", {})
        for ident, loss in losses.items():
            if not loss["went_unreachable"]:
                self.problems.append(f"{ident} never found the replay server unreachable")
            if not 0 <= loss["lost"] <= loss["bound_steps"]:
                self.problems.append(f"{ident}: lost {loss['lost']} steps, outside its bound "
                                     f"of {loss['bound_steps']}")

    def losses(self, status: dict, segment_steps: int) -> dict[str, dict[str, Any]]:
        replay = status.get("replay/0", {})
        stored = replay.get("actors", {})
        refused = int(replay.get("rejected", {}).get("d1.inconsistent", 0))
        losses = {}
        for ident in ACTORS:
            actor = status.get(f"actor/{ident}", {})
            sent, into_silence = actor.get("d1_steps_sent", 0), actor.get(
                "d1_sent_into_silence", 0)
            losses[ident] = {
                "sent": sent, "stored": stored.get(ident), "lost": sent - int(
                    stored.get(ident, 0)),
                "segments_sent_into_silence": into_silence, "refused_segments": refused,
                "bound_steps": (into_silence + refused + IN_FLIGHT_SEGMENTS) * segment_steps,
                "went_unreachable": actor.get("replays", {}).get("went_unreachable", 0),
                "silent_s": actor.get("silent_s"),
                "steps_per_s_before": self.results["actor_steps_per_s"].get(ident)}
        return losses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domain", choices=("minigrid", "montezuma"), default="minigrid")
    parser.add_argument("--profile", default="test")
    parser.add_argument("--partition-s", type=float, default=20.0)
    parser.add_argument("--pacing", choices=("cadence", "throughput", "off"), default="cadence",
                        help="replay.pacing: paced actors stop at the first unanswered status "
                        "query, unpaced ones send until the silence is found")
    parser.add_argument("--window-s", type=float, default=30.0,
                        help="how long bytes per broadcast are counted")
    parser.add_argument("--start-s", type=float, default=240.0,
                        help="how long the run may take to start learning")
    parser.add_argument("--keep", metavar="DIR", help="keep the logs in DIR")
    args = parser.parse_args(argv)
    reason = why_not_here()
    if reason:
        print(f"two_hosts: skipped: {reason}", file=sys.stderr)
        return CANNOT
    no_netem = netem_missing()
    if no_netem:
        print(f"two_hosts: no tc netem here ({no_netem}): the link gets no delay or loss, "
              "and the partition is both veth ends down", file=sys.stderr)
    hosts = Hosts(netem=not no_netem)
    with contextlib.ExitStack() as stack:
        root = Path(args.keep) if args.keep else Path(stack.enter_context(
            tempfile.TemporaryDirectory(prefix="hdqn-two-hosts-")))
        root.mkdir(parents=True, exist_ok=True)
        stack.callback(hosts.close)
        try:
            hosts.make()
        except OSError as error:
            print(f"two_hosts: cannot join the namespaces: {error}", file=sys.stderr)
            return CANNOT
        two = TwoHosts(args, hosts, root)
        stack.callback(two.end_all)
        try:
            two.run()
        except (TimeoutError, OSError) as error:  # a wait that ran out, a tc or ip that failed
            two.problems.append(str(error))
        link = "50 ms delay, 1% loss" if hosts.netem else f"no netem ({no_netem})"
        print(json.dumps({"link": link, **two.results, "problems": two.problems}, indent=1))
    return 1 if two.problems else 0


if __name__ == "__main__":
    sys.exit(main())
