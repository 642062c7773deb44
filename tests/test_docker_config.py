"""The docker set-up, as far as it can be checked without a Docker engine: the service's
configuration loads, and every port compose publishes reaches a listener that is bound
to all interfaces inside the container (a listener on the container's loopback cannot be
reached through a published port)."""

from __future__ import annotations

import re
from pathlib import Path

from service.config import load_config

DOCKER = Path(__file__).resolve().parents[1] / "docker"


def test_every_published_port_has_a_listener_reachable_in_the_container() -> None:
    cfg = load_config(DOCKER / "bonestream.toml", {})
    published = re.findall(
        r'"127\.0\.0\.1:(\d+):(\d+)(/udp)?"', (DOCKER / "compose.yaml").read_text()
    )
    inside: dict[tuple[int, str], str] = {}
    for addr in (cfg.zmq_pub, cfg.zmq_cmd, cfg.zmq_pull):
        host, port = re.fullmatch(r"tcp://([^:]+):(\d+)", addr or "").groups()  # type: ignore[union-attr]
        inside[(int(port), "tcp")] = host
    if cfg.osc_in is not None:
        inside[(cfg.osc_in, "udp")] = cfg.osc_in_host
    bonestream_ports = [(int(c), "udp" if udp else "tcp") for h, c, udp in published if h != "1883"]
    assert bonestream_ports, "compose publishes no bonestream port"
    for key in bonestream_ports:
        assert inside.get(key) == "0.0.0.0", (key, inside)
    assert cfg.state_dir == Path("/state")
