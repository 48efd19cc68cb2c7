"""`make test-compose`: docker-compose.yml built and run for real on this host.

The setup (scripts/compose_setup.py) installs and starts a Docker engine where none answers and
builds the base and hdqn images; the checks (scripts/compose_checks.py) run the stack on them,
scale it, stop and start the learner, take it down and up again. This removes the containers,
networks and volumes it made (the images stay, a cache for the next run), stops an engine it
started, and prints how long each phase took. A check that fails prints what it waited for,
with each container's last log lines.

    .venv/bin/python -m scripts.compose_run [--cold] [--compose "docker-compose"]
"""

from __future__ import annotations

import argparse
import shlex
import sys

from hdqn.common.harness.local_processes import free_port
from scripts.compose_checks import Compose, refuse_leftovers, run_stack, write_config
from scripts.compose_setup import (
    BASE_IMAGE,
    IMAGE,
    Engine,
    build_image,
    compose_command,
    ensure_base_image,
    remove_images,
)
from scripts.host_commands import LOG_DIR, Failure, Phases


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cold", action="store_true",
                        help="rebuild both images from nothing (removes them first)")
    parser.add_argument("--compose", help="the compose command (default: `docker compose` if "
                        "installed, else docker-compose)")
    parser.add_argument("--base-image", help=f"a base image to use in place of {BASE_IMAGE} "
                        "(built by debootstrap when missing)")
    args = parser.parse_args()
    LOG_DIR.mkdir(parents=True, exist_ok=True)
    phases, engine = Phases(), Engine()
    compose: Compose | None = None
    base = args.base_image or BASE_IMAGE
    code = 0
    try:
        with phases("packages"):
            engine.ensure_clients(args.compose)
        with phases("engine"):
            engine.start()
        compose = Compose(compose_command(args.compose), free_port(), IMAGE)
        print(f"   compose: {shlex.join(compose.command)}, router on {compose.connect}")
        refuse_leftovers(compose)
        with phases("compose config (GPU and test overrides)"):
            write_config(compose)
        if args.cold:
            remove_images(IMAGE, base)
        with phases(f"base image {base}"):
            ensure_base_image(engine, base)
        with phases(f"image {IMAGE}"):
            build_image(base, args.cold)
        run_stack(compose, phases)
    except (Failure, AssertionError) as error:
        print(f"\nFAILED: {error}", file=sys.stderr)
        if compose is not None:
            print(compose.diagnose(), file=sys.stderr)
        code = 1
    finally:
        with phases("clean up"):
            if compose is not None:
                try:
                    compose.remove()
                except Failure as error:
                    print(f"\nFAILED to clean up: {error}", file=sys.stderr)
                    code = 1
            engine.stop()
    print(phases.summary())
    print("make test-compose: " + ("passed" if code == 0 else "FAILED"))
    return code


if __name__ == "__main__":
    sys.exit(main())
