"""What tune.py and montecarlo.py share: preset + TOML + --set configuration, and a clean Ctrl-C."""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import tomllib


class ConfigError(Exception):
    """A bad configuration; the command prints it as one line and exits 2."""


def parse_value(text: str):
    """A --set value as TOML (numbers, booleans, lists, quoted strings), else the raw text."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def add_config_arguments(ap, presets: dict, out_default: str) -> None:
    """The options both commands share: --preset, --config, --set (merged by ``merge_config``), --out."""
    ap.add_argument("--preset", choices=sorted(presets), default="paper", help="starting configuration (default paper)")
    ap.add_argument("--config", help="TOML file overriding the preset")
    ap.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one key, repeatable")
    ap.add_argument("--out", default=out_default, help=f"run folder (default {out_default})")


def add_airframe_argument(ap) -> None:
    """--airframe FILE: the airframe every part of a job is about (dsude_jax.airframe)."""
    ap.add_argument(
        "--airframe",
        metavar="FILE",
        help="airframe file (TOML: nominal J, Ta, td, tau_d, uncertainty, limits, sensors, manoeuvre; "
        "examples/airframes/, docs/airframes.md); default: the paper's",
    )


# [scenario] keys that change the airframe's nominal model; the airframe named by --airframe
# (or the paper's) with them over it.
from ..airframe import OVERRIDE_KEYS as AIRFRAME_KEYS  # noqa: E402, F401
from ..airframe import from_config as airframe_from  # noqa: E402, F401


def merge_config(preset: dict, config_file: str | None, sets: list[str] | None, example: str) -> dict:
    """A copy of ``preset`` (sections of keys) updated by a TOML file, then by ``section.key=value``
    items; ``section.key.field=value`` sets one field of a table-valued key (a sampler's setting)."""
    cfg = json.loads(json.dumps(preset))
    allowed = ", ".join(cfg)
    if config_file:
        try:
            with open(config_file, "rb") as f:
                user = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"--config {config_file}: {e}") from None
        for section, values in user.items():
            if section not in cfg or not isinstance(values, dict):
                raise ConfigError(f"{config_file}: unknown section [{section}]; allowed {allowed}")
            cfg[section].update(values)
    for item in sets or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set {item!r}: expected section.key=value, e.g. {example}")
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        if section not in cfg:
            raise ConfigError(f"--set {item!r}: unknown section {section!r}; allowed {allowed}")
        if "." in name:
            name, field = name.split(".", 1)
            entry = cfg[section].get(name)
            cfg[section][name] = {**(entry if isinstance(entry, dict) else {}), field: parse_value(value)}
        else:
            cfg[section][name] = parse_value(value)
    return cfg


def check_keys(cfg: dict, section: str, allowed) -> None:
    unknown = set(cfg[section]) - set(allowed)
    if unknown:
        raise ConfigError(f"[{section}]: unknown key(s) {sorted(unknown)}; allowed {sorted(allowed)}")


@contextlib.contextmanager
def stop_on_sigint(message):
    """Yield a list that becomes non-empty at the first Ctrl-C (after printing ``message``); the job
    polls it between units of work, so what it writes always describes finished units. A second
    Ctrl-C raises KeyboardInterrupt as usual. ``message`` may be a callable, asked at the Ctrl-C:
    None from it means that moment has nothing to finish, and the Ctrl-C aborts. Outside the main
    thread (no signals) it only yields."""
    stop: list = []
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def on_sigint(signum, frame):
        signal.signal(signal.SIGINT, previous)
        text = message() if callable(message) else message
        if text is None:
            raise KeyboardInterrupt
        print(text, file=sys.stderr)
        stop.append(True)

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)
