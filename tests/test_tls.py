"""The TLS example (docs/zenoh-tls.json5), as a user adapts it, joins a TLS router, and plain TCP
to the same router is refused: the processes' Zenoh sessions take the config file they are given.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from tests.conftest import hdqn_command, reported_port, wait_until

pytestmark = pytest.mark.slow


def _certificates(folder: Path) -> dict[str, Path]:
    """A CA and a router certificate for localhost and 127.0.0.1, made with openssl."""
    names = {n: folder / n for n in ("ca.key", "ca.pem", "router.key", "router.csr",
                                      "router.pem", "san.cnf")}
    names["san.cnf"].write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for argv in (
        ["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=hdqn CA",
         "-keyout", names["ca.key"], "-out", names["ca.pem"]],
        ["req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=localhost",
         "-keyout", names["router.key"], "-out", names["router.csr"]],
        ["x509", "-req", "-days", "2", "-in", names["router.csr"], "-CA", names["ca.pem"],
         "-CAkey", names["ca.key"], "-CAcreateserial", "-extfile", names["san.cnf"],
         "-out", names["router.pem"]],
    ):
        subprocess.run(["openssl", *map(str, argv)], check=True, capture_output=True,
                       timeout=60)
    return names


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")
def test_tls_example_config_joins_a_tls_router_and_plain_tcp_does_not(tmp_path, processes):
    certs = _certificates(tmp_path)
    router_config = tmp_path / "router.json5"
    router_config.write_text(  # any free port: the router writes the one it got
        f'{{ listen: {{ endpoints: ["tls/127.0.0.1:0"] }}, transport: {{ link: {{ '
        f'protocols: ["tls"], tls: {{ listen_certificate: "{certs["router.pem"]}", '
        f'listen_private_key: "{certs["router.key"]}" }} }} }} }}')
    router = processes.start(hdqn_command("router", "--zenoh-config", str(router_config),
                                          "--port-file", str(tmp_path / "router.port")),
                             log_path=tmp_path / "router.log")
    port = reported_port(tmp_path / "router.port", router)
    # The example as a user adapts it: the router's address and where the CA certificate is.
    example = (Path(__file__).parents[1] / "docs" / "zenoh-tls.json5").read_text()
    client_config = tmp_path / "client.json5"
    client_config.write_text(example.replace("tls/router:7447", f"tls/localhost:{port}")
                             .replace("/certs/ca.pem", str(certs["ca.pem"])))
    processes.start(hdqn_command("replay", "--zenoh-config", str(client_config), "--profile",
                                 "test", "--run", "tls", "--set",
                                 f"run.run_dir={tmp_path / 'run'}"),
                    log_path=tmp_path / "replay.log")

    def health(*zenoh_options: str) -> subprocess.CompletedProcess:
        return subprocess.run(hdqn_command("health", "replay", "--run", "tls", "--set",
                                           "zenoh.connect_timeout_s=2", *zenoh_options),
                              capture_output=True, text=True, timeout=60)

    wait_until(lambda: health("--zenoh-config", str(client_config)).returncode == 0, 60,
               "the replay server alive over TLS", every_s=1.0)
    assert health("--connect", f"tcp/127.0.0.1:{port}").returncode == 5  # plain TCP: refused
