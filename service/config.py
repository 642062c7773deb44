"""``bonestream serve`` configuration: a TOML file, then command-line flags over it.

Every flag but ``--config`` and ``-v`` has a TOML twin with the same name (dashes become
underscores), at the top level of the file or in a ``[serve]`` table (and a few keys,
``osc_in_host``, ``max_backlog_ms``, ``status_interval``, ``ingest_queue``, ``sndhwm``, have
no flag)::

    stage = "studio-a"
    state_dir = "/var/lib/bonestream"
    zmq_sub = ["tcp://127.0.0.1:5550"]
    zmq_pull = "tcp://127.0.0.1:5551"
    osc_in = 9000
    zmq_pub = "tcp://127.0.0.1:5560"
    zmq_cmd = "tcp://127.0.0.1:5561"
    osc_out = ["127.0.0.1:9001"]
    vmc_out = ["127.0.0.1:39539"]
    mqtt = "mqtt://127.0.0.1:1883"
    window = 60.0

Precedence: built-in defaults < file < flags (a flag given on the command line always
wins). Every default binds 127.0.0.1 only: exposing a mocap service on a network is a
decision the operator writes down, not an accident. A port of ``*`` (ZeroMQ) or ``0``
(OSC) picks a free port; the bound addresses are printed in the ``ready`` line.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from service import protocol as P
from service.session import SessionSettings

__all__ = ["ConfigError", "MqttTarget", "ServeConfig", "load_config", "parse_hostport"]


class ConfigError(ValueError):
    """A configuration value is unusable; the message names the key and what it expects."""


@dataclass(frozen=True)
class MqttTarget:
    """Where the MQTT broker is (``mqtt://HOST:PORT``)."""

    host: str
    port: int = 1883


@dataclass(frozen=True)
class ServeConfig:
    """Everything ``serve`` needs. Field names are the TOML keys."""

    stage: str = P.DEFAULT_STAGE
    state_dir: Path | None = None
    zmq_sub: tuple[str, ...] = ()
    zmq_pull: str | None = None
    osc_in: int | None = None
    osc_in_host: str = "127.0.0.1"
    zmq_pub: str = "tcp://127.0.0.1:5560"
    zmq_cmd: str = "tcp://127.0.0.1:5561"
    osc_out: tuple[tuple[str, int], ...] = ()
    vmc_out: tuple[tuple[str, int], ...] = ()  # VMC protocol targets (service.vmc)
    vmc_hz: float = 60.0  # VMC receivers animate at display rate: decimated to this
    mqtt: MqttTarget | None = None
    mqtt_pose_hz: float = 0.0
    window: float = 60.0
    refit_every: float = 2.0
    min_seconds: float = 5.0
    rate: float = 120.0
    status_interval: float = 0.5  # PROTOCOL.md: at least once a second (0.2 s ticker, lag)
    ingest_queue: int = 2048
    max_backlog_ms: float = 100.0
    sndhwm: int = 1000
    axes: str = "native"
    input_up: str = "z"  # the incoming positions' up axis (a Y-up source: "y")
    extra: Mapping[str, Any] = field(default_factory=dict)

    def session_settings(self) -> SessionSettings:
        return SessionSettings(
            stage=self.stage,
            window_s=self.window,
            refit_every_s=self.refit_every,
            min_seconds=self.min_seconds,
            rate=self.rate,
            status_interval_s=self.status_interval,
            state_dir=self.state_dir,
            axes=self.axes,
            input_up=self.input_up,
        )


def parse_hostport(s: str, what: str = "address") -> tuple[str, int]:
    """``HOST:PORT`` -> ``(host, port)``; raises :class:`ConfigError`."""
    host, sep, port = str(s).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{what} must be HOST:PORT (e.g. 127.0.0.1:9001), got {s!r}")
    return host.strip("[]"), int(port)


def _mqtt(url: str) -> MqttTarget:
    u = urlsplit(url if "://" in url else f"mqtt://{url}")
    if u.scheme != "mqtt" or not u.hostname:
        raise ConfigError(f"mqtt must be mqtt://HOST:PORT, got {url!r} (TLS is not supported yet)")
    try:
        port = u.port or 1883
    except ValueError as exc:
        raise ConfigError(f"mqtt port in {url!r} is not a number") from exc
    return MqttTarget(u.hostname, port)


def _pos_float(v: Any, key: str, *, zero_ok: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{key} must be a number, got {v!r}")
    if not (v >= 0 if zero_ok else v > 0):
        raise ConfigError(f"{key} must be {'>= 0' if zero_ok else '> 0'}, got {v!r}")
    return float(v)


def _coerce(key: str, v: Any) -> Any:
    """One raw value (from TOML or argparse) to the field's type, with a clear error."""
    if key in ("zmq_sub",):
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, list | tuple) or not all(isinstance(a, str) for a in v):
            raise ConfigError(f"{key} must be a list of ZeroMQ addresses, got {v!r}")
        return tuple(v)
    if key in ("osc_out", "vmc_out"):
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, list | tuple):
            raise ConfigError(f"{key} must be a list of HOST:PORT strings, got {v!r}")
        return tuple(parse_hostport(a, key) for a in v)
    if key == "mqtt":
        if v is None or v == "":
            return None
        if not isinstance(v, str):
            raise ConfigError(f"mqtt must be a string mqtt://HOST:PORT, got {v!r}")
        return _mqtt(v)
    if key == "state_dir":
        return None if v in (None, "") else Path(str(v)).expanduser()
    if key == "osc_in":
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 65535:
            raise ConfigError(f"osc_in must be a UDP port number (0 = any free port), got {v!r}")
        return v
    if key in ("zmq_pull",):
        return None if v in (None, "") else str(v)
    if key in ("zmq_pub", "zmq_cmd", "osc_in_host"):
        if not isinstance(v, str) or not v:
            raise ConfigError(f"{key} must be a non-empty string, got {v!r}")
        return v
    if key == "axes":
        from solver.axes import PRESETS

        if v not in PRESETS:
            raise ConfigError(f"axes must be one of {', '.join(sorted(PRESETS))}, got {v!r}")
        return str(v)
    if key == "input_up":
        from service.session import INPUT_UP

        if v not in INPUT_UP:
            raise ConfigError(f"input_up must be one of {', '.join(INPUT_UP)}, got {v!r}")
        return str(v)
    if key == "stage":
        try:
            P.topic(str(v), "status")
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"stage: {exc}") from exc
        return str(v)
    if key == "window":
        from solver.calibrate import MAX_WINDOW_S

        w = _pos_float(v, key)
        if w > MAX_WINDOW_S:  # the calibrator allocates its whole window up front
            raise ConfigError(f"window must be at most {MAX_WINDOW_S:g} s, got {v!r}")
        return w
    if key in ("rate", "status_interval", "refit_every", "vmc_hz", "max_backlog_ms"):
        return _pos_float(v, key)
    if key in ("min_seconds", "mqtt_pose_hz"):
        return _pos_float(v, key, zero_ok=True)
    if key in ("ingest_queue", "sndhwm"):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{key} must be a positive integer, got {v!r}")
        return v
    raise ConfigError(f"unknown setting {key!r}")  # pragma: no cover


_KEYS = frozenset(f.name for f in fields(ServeConfig)) - {"extra"}


def load_config(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> ServeConfig:
    """Defaults, then the TOML file at ``path`` (if any), then ``overrides`` (flags given;
    ``None`` values mean "not given" and are skipped). Raises :class:`ConfigError`."""
    values: dict[str, Any] = {}
    if path is not None:
        try:
            doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise ConfigError(f"cannot read config file {path}: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc
        table = doc.get("serve", {})
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [serve] must be a table")
        merged = {k: v for k, v in doc.items() if k != "serve"} | table
        unknown = sorted(set(merged) - _KEYS)
        if unknown:
            raise ConfigError(
                f"{path}: unknown setting(s) {unknown}; known: {', '.join(sorted(_KEYS))}"
            )
        values.update(merged)
    for k, v in (overrides or {}).items():
        if v is not None:
            values[k] = v
    cfg = ServeConfig()
    return replace(cfg, **{k: _coerce(k, v) for k, v in values.items()})
