"""Every setting of a training run, in one typed place (CleanRL's `Args`, Sample Factory's
`cfg.py`): what `cbl train` and `cbl learner` take from their flags and from a run file
(`--config run.toml`, flags overriding it), check once, and hand to the launcher and the
learner. The learner serves it to the actors in the run's `run_config` message (its
`config` field, docs/wire-protocol.md) and records it in summary.json.

Each field's docstring is its help: the CLI's `--help` and `--print-config`'s comments are
made from them, so a setting's default and meaning are written here only.

What a run derives from these (the skill model, the episode and SAC settings of the method
under `settings`, the policy's sizes) is built by `cbl.run.launcher.make_run_config`.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import re
from dataclasses import dataclass
from pathlib import Path

from cbl_core.delivery import SPOOL_MESSAGES
from cbl_core.errors import CBLError
from cbl_core.names import MAX_SEED, METHODS, SETTINGS, TASK_IDS
from cbl_core.wire import BROADCAST_EVERY, MIN_MESSAGE_BYTES

ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")


@dataclass(frozen=True)
class RunConfig:
    task: str | None = None
    """the task, one of cbl_core.names.TASK_IDS (required unless resuming)"""
    method: str | None = None
    """the Table I method, one of cbl_core.names.METHODS (required unless resuming)"""
    run_dir: str | None = None
    """the output directory: metrics.csv, policy.pt, summary.json, learning_curve.png (required unless resuming)"""
    seed: int = 0
    """the run seed: the actors' IC streams and the networks' initialisation (cbl_core.names)"""
    settings: str = "project"
    """project: this project's exploration, its tool check in both constraints, constrained evaluation;
    paper: exploration as wide as the paper's (15 cm, 0.8 rad, no action cost or mean pull), the paper's
    constraint in training only (learner/configs.py, actors/skill_episode.py; docs/results.md)"""
    local: bool = False
    """one process and no Zenoh: one actor episode, then the updates it allows (Sample Factory's serial mode)"""
    episodes: int = 1000
    """training episodes of a local run"""
    actors: int | None = None
    """actor processes of a distributed run (none: the cores left after the learner, at least 1)"""
    budget_episodes: int | None = None
    """a distributed run stops after this many episodes"""
    budget_updates: int | None = None
    """a distributed run stops after this many SAC updates"""
    budget_seconds: float | None = None
    """a distributed run stops after this many seconds"""
    broadcast_every: int = BROADCAST_EVERY
    """SAC updates between weight broadcasts (fewer: less policy lag, more bytes; cbl_core.wire)"""
    eval_episodes: int = 20
    """held-out evaluation ICs at the end (0 skips it, e.g. on a host without Vulkan)"""
    replay_capacity: int | None = None
    """transitions the replay holds, the oldest overwritten past it (none: the method's, 100000)"""
    spool_messages: int = SPOOL_MESSAGES
    """unacknowledged messages each actor keeps, the oldest dropped and counted past it (cbl_core.delivery)"""
    max_message_bytes: int | None = None
    """larger incoming messages are counted and dropped (none: cbl_core.wire.MAX_MESSAGE_BYTES, 64 MiB)"""
    max_messages_per_s: float | None = 100.0
    """messages per second one sender identity (an actor and its restarts) may send the learner, averaged
    over 5 s: the excess is counted and dropped, and an actor's spool sends it again (none: no limit;
    learner/rate_limit.py)"""
    listen: str | None = None
    """the learner's Zenoh endpoint (none: tcp/127.0.0.1:7447, or a free port where that is taken)"""

    # ------------------------------------------------------------------ building and checking
    @classmethod
    def from_dict(cls, d: dict, source: str = "the run config") -> "RunConfig":
        """A checked config from a dict (a run file's table, the wire's `config`); an unknown
        key or a wrong type is a one-line error naming `source`."""
        if not isinstance(d, dict):
            raise CBLError(f"{source}: expected a table of settings, got {type(d).__name__}")
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise CBLError(f"{source}: unknown setting {unknown[0]!r} (known: {', '.join(known)})")
        values = {}
        for name, value in d.items():
            values[name] = _typed(name, value, known[name].type, source)
        return cls(**values).checked(source)

    @classmethod
    def load(cls, path, overrides: dict | None = None) -> "RunConfig":
        """A run file (TOML, the keys of this class at its top level), then `overrides` (the
        flags given) over it."""
        return cls.from_dict({**read_toml(path), **(overrides or {})}, str(path))

    def replace(self, **changes) -> "RunConfig":
        return dataclasses.replace(self, **changes).checked()

    def checked(self, source: str = "the run config") -> "RunConfig":
        """Itself, or a one-line error for the first setting out of range."""
        def bad(name, why):
            raise CBLError(f"{source}: {name} {why}")

        if self.task is not None and self.task not in TASK_IDS:
            bad("task", f"{self.task!r} is not one of {', '.join(TASK_IDS)}")
        if self.method is not None and self.method not in METHODS:
            bad("method", f"{self.method!r} is not one of {', '.join(METHODS)}")
        if self.settings not in SETTINGS:
            bad("settings", f"{self.settings!r} is not one of {', '.join(SETTINGS)}")
        if not 0 <= self.seed <= MAX_SEED:
            bad("seed", f"must be in [0, {MAX_SEED}], got {self.seed}")
        for name, lo in (("episodes", 1), ("actors", 1), ("budget_episodes", 1), ("budget_updates", 1),
                         ("broadcast_every", 1), ("eval_episodes", 0), ("replay_capacity", 1),
                         ("spool_messages", 1), ("max_message_bytes", MIN_MESSAGE_BYTES)):
            v = getattr(self, name)
            if v is not None and v < lo:
                bad(name, f"must be at least {lo}, got {v}")
        for name in ("budget_seconds", "max_messages_per_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                bad(name, f"must be positive, got {v}")
        if self.listen is not None:
            try:
                check_endpoint(self.listen)
            except CBLError as e:
                bad("listen:", str(e))
        return self

    def require_run(self) -> "RunConfig":
        """Itself once task, method and run directory are known (after a resume filled them)."""
        missing = [n for n in ("task", "method", "run_dir") if getattr(self, n) is None]
        if missing:
            raise CBLError("missing " + ", ".join("--" + n.replace("_", "-") for n in missing))
        return self

    def require_budget(self) -> "RunConfig":
        """Itself where a distributed run has a budget to stop at."""
        if all(b is None for b in (self.budget_episodes, self.budget_updates, self.budget_seconds)):
            raise CBLError("give a budget: --budget-episodes, --budget-updates or --budget-seconds")
        return self

    @property
    def budgets(self) -> dict:
        return {"budget_episodes": self.budget_episodes, "budget_updates": self.budget_updates,
                "budget_seconds": self.budget_seconds}

    # ------------------------------------------------------------------ writing
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        """The settings as a run file `load` reads back; an unset one (none) as a comment."""
        docs = field_docs()
        lines = ["# cbl run settings (cbl train --config FILE; flags override them)"]
        for name, value in self.to_dict().items():
            lines.append("# " + " ".join(docs[name].split()))
            lines.append(f"# {name} =   (unset)" if value is None else f"{name} = {_toml_value(value)}")
        return "\n".join(lines) + "\n"


def read_toml(path) -> dict:
    """A run file's table, or a one-line error."""
    import tomllib

    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise CBLError(f"run config {p} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CBLError(f"run config {p} cannot be read ({e.__class__.__name__})") from None
    except tomllib.TOMLDecodeError as e:
        raise CBLError(f"run config {p} is not TOML: {e}") from None


def field_docs() -> dict:
    """Each RunConfig field's docstring, from this file's source (the help of the CLI's flags)."""
    global _DOCS
    if _DOCS is None:
        body = ast.parse(inspect.getsource(RunConfig)).body[0].body
        _DOCS = {}
        for prev, node in zip(body, body[1:]):
            if (isinstance(prev, ast.AnnAssign) and isinstance(node, ast.Expr)
                    and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)):
                _DOCS[prev.target.id] = " ".join(node.value.value.split())
    return _DOCS


_DOCS = None


def check_endpoint(text: str) -> str:
    """A Zenoh locator, e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447, or a one-line error saying why."""
    proto, _, addr = str(text).partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ENDPOINT_PROTOCOLS or not host:
        raise CBLError(f"bad Zenoh endpoint {text!r} (expected e.g. tcp/127.0.0.1:7447)")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise CBLError(f"bad port in Zenoh endpoint {text!r}")
    return text


def _typed(name: str, value, annotation: str, source: str):
    """`value` as the field's type: bool, int, float or str, each optionally none."""
    kind = re.sub(r"\s*\|\s*None", "", annotation)
    ok = {"bool": isinstance(value, bool),
          "int": isinstance(value, int) and not isinstance(value, bool),
          "float": isinstance(value, (int, float)) and not isinstance(value, bool),
          "str": isinstance(value, str)}[kind]
    if value is None and "None" in annotation:
        return None
    if not ok:
        raise CBLError(f"{source}: {name} must be {'an' if kind == 'int' else 'a'} {kind}, got {value!r}")
    return float(value) if kind == "float" else value


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
