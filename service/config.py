"""The fleet file: robot classes and which robot ids belong to which class (TOML, stdlib tomllib).

    [server]                       # optional; all keys optional
    queue_size = 10000             # learning work items held (observes + commands); oldest dropped
    publish_interval = 0.05        # s; how stale the model that predict reads may be, at most
    publish_budget = 1000.0        # model publications per second over all robots (0: no limit); with
                                   # more robots learning than that allows, each is published less often
    summary_interval = 1.0         # s; period of per-robot model summaries sent to the recorder
    summary_budget = 200.0         # summary records per second over all robots (0: no limit); a larger
                                   # fleet gets each robot's summary less often than summary_interval
    max_robots = 1000              # robots held at most; contact from more is refused ("overloaded")
    evict_idle_s = 30.0            # at the cap, a robot that never paired a sample and has been silent
                                   # this long makes room for a new one (the longest silent first)
    new_robots_per_s = 50.0        # new robot ids admitted per second over all senders (0: no limit)
    new_robots_burst = 200         # ... and at most this many at once
    learning = "thread"            # where the learning worker runs: "thread" (in the server's process)
                                   # or "process" (a child process of its own: predicts never share
                                   # the interpreter lock with learning; service/learning_process.py)

    [classes.ssl]
    preset = "ssl_omni"            # optional: start from a shipped preset (service/presets/*.toml)
    learner = "lwpr"               # lwpr | rls | sogp
    tau = 0.1                      # s, command -> measurement delay (sender's clock); a number alone is
                                   # fixed; "auto": measured online from the preset's tau (docs/wire.md);
                                   # without tau, the preset's
    tau_auto = true                # optional: measure τ starting from tau (true), or keep it fixed (false)
    tolerance = 0.01               # s, pairing tolerance around t_meas - tau
    history = 2048                 # commands kept per robot for pairing
    [classes.ssl.params]           # learner hyper-parameters (merged over the preset's)
    init_D = 50.0
    [classes.ssl.settings]         # CompensatorSettings (merged over the preset's)
    min_samples = 800

    [robots]
    default = "ssl"                # class of ids that match no pattern
    admit = "any"                  # "listed": only ids that match a pattern are admitted (exact ids
                                   # are patterns too); every other id is refused ("bad_robot_id")
    [robots.patterns]              # first match wins; fnmatch-style globs on the robot id
    "tracked*" = "tracked"

Unknown keys anywhere are a ConfigError naming the full key path (``classes.ssl.settings.n_axis``).
"""
from __future__ import annotations

import dataclasses
import fnmatch
import functools
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ffcomp.schemas.keys import is_robot_id
from ffcomp.service.compensator import Compensator, CompensatorSettings
from ffcomp.service.errors import ConfigError
from ffcomp.service.learners import REGISTRY, learner_params, make

PRESETS: tuple[str, ...] = ("ssl_omni", "tracked")
DEFAULT_FLEET = "default_fleet"

INPUT_LIMIT_FACTOR = 1000.0
"""an input (v_des, a_des, extra, v_meas) beyond this many times its class's input bound is refused:
no robot reaches it, and 1e154 or more overflows the squared error statistics to inf"""

_CLASS_KEYS = ("preset", "learner", "tau", "tau_auto", "tolerance", "history", "params", "settings")
_SERVER_KEYS = ("queue_size", "publish_interval", "publish_budget", "summary_interval", "summary_budget", "max_robots",
                "evict_idle_s", "new_robots_per_s", "new_robots_burst", "learning")
LEARNING_MODES = ("thread", "process")
_TOP_KEYS = ("server", "classes", "robots")
_ROBOTS_KEYS = ("default", "patterns", "admit")
ADMIT = ("any", "listed")


@dataclass(frozen=True)
class ServerSettings:
    queue_size: int = 10_000
    publish_interval: float = 0.05
    publish_budget: float = 1000.0
    summary_interval: float = 1.0
    summary_budget: float = 200.0
    max_robots: int = 1000
    evict_idle_s: float = 30.0
    new_robots_per_s: float = 50.0
    new_robots_burst: int = 200
    learning: str = "thread"


@dataclass(frozen=True)
class RobotClass:
    name: str
    learner: str
    params: dict[str, Any]
    settings: CompensatorSettings
    tau: float
    tolerance: float
    history: int
    tau_auto: bool = False
    """tau = "auto": pairing follows the measured delay (service/delay.py), starting from ``tau``"""

    @functools.cached_property
    def input_limits(self) -> tuple[float, ...]:
        """Per learner input (v axes, a axes, extras): the largest magnitude accepted on the wire
        (INPUT_LIMIT_FACTOR times the input bound); v_meas takes the v axes' limits."""
        s = self.settings
        bounds = np.broadcast_to(np.asarray(s.input_bounds, dtype=np.float64), (s.n_in,))
        return tuple(float(INPUT_LIMIT_FACTOR * b) for b in bounds)

    @functools.cached_property
    def smallest_limit(self) -> float:
        return min(self.input_limits)

    def make_compensator(self) -> Compensator:
        s = self.settings
        return Compensator(make(self.learner, s.n_in, s.n_axes, **self.params), s)

    def config_dict(self) -> dict[str, Any]:
        """The AdminConfig ``config`` object."""
        return {
            "learner": self.learner,
            "params": dict(self.params),
            "settings": self.settings.to_dict(),
            "tau": self.tau,
            "tolerance": self.tolerance,
            "history": self.history,
            "tau_auto": self.tau_auto,
        }


@dataclass(frozen=True)
class FleetConfig:
    classes: dict[str, RobotClass]
    default_class: str
    patterns: tuple[tuple[str, str], ...] = ()
    server: ServerSettings = field(default_factory=ServerSettings)
    source: str = "<default>"
    admit: str = "any"

    def admits(self, robot: str) -> bool:
        """May this id become a robot of this server? (robots.admit)"""
        return self.admit == "any" or any(fnmatch.fnmatchcase(robot, p) for p, _ in self.patterns)

    def class_for(self, robot: str) -> RobotClass:
        for pattern, cls in self.patterns:
            if fnmatch.fnmatchcase(robot, pattern):
                return self.classes[cls]
        return self.classes[self.default_class]

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "server": dataclasses.asdict(self.server),
            "classes": {n: c.config_dict() for n, c in self.classes.items()},
            "robots": {"default": self.default_class, "patterns": dict(self.patterns), "admit": self.admit},
        }


# ----------------------------------------------------------------------------- loading
def load_fleet(path: str | Path | None = None) -> FleetConfig:
    """Read a fleet file (None: the shipped default fleet). Raises ConfigError naming the key."""
    if path is None:
        return parse_fleet(_preset_text(DEFAULT_FLEET), source=f"<preset {DEFAULT_FLEET}>")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read fleet file {p}: {exc.strerror or exc}") from None
    return parse_fleet(text, source=str(p))


def parse_fleet(text: str, source: str = "<string>") -> FleetConfig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    try:
        return _fleet(doc, source)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def preset(name: str) -> dict[str, Any]:
    """The raw class table of a shipped preset."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    return tomllib.loads(_preset_text(name))


def _preset_text(name: str) -> str:
    return resources.files("ffcomp.service").joinpath("presets", f"{name}.toml").read_text(encoding="utf-8")


def _fleet(doc: dict[str, Any], source: str) -> FleetConfig:
    _known(doc, _TOP_KEYS, "")
    server = _server(_table(doc, "server", ""))
    classes_t = _table(doc, "classes", "")
    if not classes_t:
        raise ConfigError("classes: at least one robot class is needed (e.g. [classes.ssl] preset = \"ssl_omni\")")
    classes = {name: _robot_class(name, _table(classes_t, name, "classes")) for name in classes_t}
    robots = _table(doc, "robots", "")
    _known(robots, _ROBOTS_KEYS, "robots")
    default = robots.get("default", next(iter(classes)) if len(classes) == 1 else None)
    if default is None:
        raise ConfigError(f"robots.default: missing; name the class of unmatched robots (one of {', '.join(classes)})")
    if not isinstance(default, str) or default not in classes:
        raise ConfigError(f"robots.default: {default!r} is not a class; known: {', '.join(classes)}")
    patterns_t = _table(robots, "patterns", "robots")
    patterns = []
    for pattern, cls in patterns_t.items():
        if not isinstance(cls, str) or cls not in classes:
            raise ConfigError(f"robots.patterns.{_key(pattern)}: {cls!r} is not a class; known: {', '.join(classes)}")
        patterns.append((pattern, cls))
    admit = robots.get("admit", "any")
    if admit not in ADMIT:
        raise ConfigError(f"robots.admit: {admit!r} is not one of {', '.join(ADMIT)}")
    return FleetConfig(classes=classes, default_class=default, patterns=tuple(patterns), server=server, source=source,
                       admit=admit)


def _robot_class(name: str, t: dict[str, Any]) -> RobotClass:
    path = f"classes.{_key(name)}"
    if not is_robot_id(name):
        raise ConfigError(f"{path}: class names must match [A-Za-z0-9_-]{{1,64}}")
    _known(t, _CLASS_KEYS, path)
    base: dict[str, Any] = {}
    if "preset" in t:
        if not isinstance(t["preset"], str) or t["preset"] not in PRESETS:
            raise ConfigError(f"{path}.preset: {t['preset']!r} is not a preset; known: {', '.join(PRESETS)}")
        base = preset(t["preset"])
    learner = t.get("learner", base.get("learner"))
    if learner is None:
        raise ConfigError(f"{path}.learner: missing (one of {', '.join(sorted(REGISTRY))}), or give a preset")
    if not isinstance(learner, str) or learner not in REGISTRY:
        raise ConfigError(f"{path}.learner: {learner!r} is not a learner; known: {', '.join(sorted(REGISTRY))}")
    # A preset's params belong to its learner; for another learner the preset may name its own
    # (learner_params.<name>), else that learner's defaults.
    if learner == base.get("learner"):
        params = dict(base.get("params", {}))
    else:
        params = dict(base.get("learner_params", {}).get(learner, {}))
    params.update(_table(t, "params", path))
    known_params = learner_params(learner)
    unknown = sorted(set(params) - set(known_params))
    if unknown:
        raise ConfigError(
            f"{path}.params.{unknown[0]}: unknown parameter for learner {learner!r}"
            f"{' (also: ' + ', '.join(unknown[1:]) + ')' if unknown[1:] else ''}; known: {', '.join(sorted(known_params))}"
        )
    settings_d = dict(base.get("settings", {}))
    settings_d.update(_table(t, "settings", path))
    known_settings = CompensatorSettings.__dataclass_fields__
    unknown = sorted(set(settings_d) - set(known_settings))
    if unknown:
        raise ConfigError(f"{path}.settings.{unknown[0]}: unknown setting; known: {', '.join(sorted(known_settings))}")
    try:
        settings = CompensatorSettings.from_dict(settings_d)
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"{path}.settings: {exc}") from None
    # tau = "auto" measures τ from the preset's (or the default) τ; tau_auto says whether a τ is
    # measured (from that τ) or fixed; a number alone fixes τ, also over a preset that measures it;
    # neither takes the preset's τ, measured if the preset says so
    given, flag = t.get("tau"), t.get("tau_auto")
    if isinstance(given, str) and given != "auto":
        raise ConfigError(f'{path}.tau: must be a finite number >= 0 or "auto", got {given!r}')
    if flag is not None and not isinstance(flag, bool):
        raise ConfigError(f"{path}.tau_auto: must be true or false, got {flag!r}")
    if given == "auto" or flag is not None:
        tau_auto = given == "auto" or bool(flag)
    else:
        tau_auto = given is None and base.get("tau_auto", False) is True
    tau = _number(base.get("tau", 0.1) if given is None or given == "auto" else given, f"{path}.tau", minimum=0.0)
    tolerance = _number(t.get("tolerance", base.get("tolerance", 0.01)), f"{path}.tolerance", minimum=0.0)
    history = _integer(t.get("history", base.get("history", 2048)), f"{path}.history", minimum=1)
    cls = RobotClass(name, learner, params, settings, tau, tolerance, history, tau_auto)
    try:
        cls.make_compensator()  # parameter values are checked by the learner's constructor
    except (ConfigError, TypeError, ValueError) as exc:
        raise ConfigError(f"{path}.params: {exc}") from None
    return cls


def preset_class(preset_name: str, learner: str | None = None, *, params: dict[str, Any] | None = None,
                 settings: dict[str, Any] | None = None, name: str | None = None) -> RobotClass:
    """The robot class a fleet file gets from ``[classes.NAME] preset = preset_name`` (optionally
    with ``learner``, ``params`` and ``settings`` over it): what the experiments and the demo run."""
    t: dict[str, Any] = {"preset": preset_name}
    if learner is not None:
        t["learner"] = learner
    if params:
        t["params"] = dict(params)
    if settings:
        t["settings"] = dict(settings)
    cls_name = name or f"{preset_name}_{learner or 'preset'}".replace(".", "_")
    try:
        return _robot_class(cls_name, t)
    except ConfigError as exc:
        raise ConfigError(f"preset {preset_name}: {exc}") from None


def _server(t: dict[str, Any]) -> ServerSettings:
    _known(t, _SERVER_KEYS, "server")
    d = ServerSettings()
    return ServerSettings(
        queue_size=_integer(t.get("queue_size", d.queue_size), "server.queue_size", minimum=1),
        publish_interval=_number(t.get("publish_interval", d.publish_interval), "server.publish_interval", minimum=0.0),
        publish_budget=_number(t.get("publish_budget", d.publish_budget), "server.publish_budget", minimum=0.0),
        summary_interval=_number(t.get("summary_interval", d.summary_interval), "server.summary_interval", minimum=0.0),
        summary_budget=_number(t.get("summary_budget", d.summary_budget), "server.summary_budget", minimum=0.0),
        max_robots=_integer(t.get("max_robots", d.max_robots), "server.max_robots", minimum=1),
        evict_idle_s=_number(t.get("evict_idle_s", d.evict_idle_s), "server.evict_idle_s", minimum=0.0),
        new_robots_per_s=_number(t.get("new_robots_per_s", d.new_robots_per_s), "server.new_robots_per_s", minimum=0.0),
        new_robots_burst=_integer(t.get("new_robots_burst", d.new_robots_burst), "server.new_robots_burst", minimum=1),
        learning=_choice(t.get("learning", d.learning), "server.learning", LEARNING_MODES),
    )


def _choice(v: Any, path: str, choices: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in choices:
        raise ConfigError(f"{path} must be one of {', '.join(repr(c) for c in choices)}, got {v!r:.60}")
    return v


# ----------------------------------------------------------------------------- helpers
def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else f'"{k}"'


def _known(t: dict[str, Any], known: tuple[str, ...], path: str) -> None:
    unknown = [k for k in t if k not in known]
    if unknown:
        full = f"{path}.{_key(unknown[0])}" if path else _key(unknown[0])
        more = f" (also: {', '.join(unknown[1:])})" if unknown[1:] else ""
        raise ConfigError(f"{full}: unknown key{more}; known: {', '.join(known)}")


def _table(t: dict[str, Any], key: str, path: str) -> dict[str, Any]:
    v = t.get(key, {})
    if not isinstance(v, dict):
        full = f"{path}.{_key(key)}" if path else key
        raise ConfigError(f"{full}: must be a table, got {type(v).__name__} {v!r:.60}")
    return v


def _number(v: Any, path: str, minimum: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < minimum:
        raise ConfigError(f"{path}: must be a finite number >= {minimum:g}, got {v!r}")
    return float(v)


def _integer(v: Any, path: str, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise ConfigError(f"{path}: must be an integer >= {minimum}, got {v!r}")
    return v
