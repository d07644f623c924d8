"""Task names -> constructors, as a literal dict of partials.

Task ids are versioned (`navigation-6-v0`); the unversioned name is an alias
of the latest version. A change to a task's dynamics, reward, observation or
reset adds a new version (keeping the old one constructible where cheap) and
a line in CHANGELOG.md.

`make("navigation-6", backend="mjx", episode_length=50)` builds the task
with those config overrides; nested config fields are dataclasses, given
whole (`scales=Scales(...)`) or as a dict of the fields to change
(`scales={"collision": 2.0}`, as JSON overrides from the command line give
them); lists become tuples.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import re

import jax

from mamujoco_tasks import core, coverage, foraging, navigation, teams

_ROBOT_COUNTS = range(2, 16)

# Each family's versions: version -> the config function of that version
# (`config_v0` kept so that old numbers stay reproducible; `default_config`
# is the latest). CHANGELOG.md says what changed between them.
_NAV_VERSIONS = {0: navigation.config_v0, 1: navigation.default_config}
_COV_VERSIONS = {0: coverage.config_v0, 1: coverage.default_config}
_FORAGE_VERSIONS = {0: foraging.config_v0, 1: foraging.default_config}

TASKS = {
    **{
        f"navigation-{n}-v{v}": functools.partial(navigation.Navigation, cfg, num_robots=n)
        for v, cfg in _NAV_VERSIONS.items()
        for n in _ROBOT_COUNTS
    },
    # The seed's own navigation reward (navigation.py's "paper" scheme).
    **{
        f"navigation-paper-{n}-v1": functools.partial(navigation.Navigation, navigation.config_paper, num_robots=n)
        for n in _ROBOT_COUNTS
    },
    # Heterogeneous teams (teams.py): haulers, then scouts, by agent id.
    **{
        f"navigation-hetero-{n}-v1": functools.partial(
            navigation.Navigation, navigation.default_config, num_robots=n, team=teams.haulers_then_scouts(n)
        )
        for n in _ROBOT_COUNTS
    },
    **{
        f"coverage-{n}x{m}-v{v}": functools.partial(coverage.Coverage, cfg, num_sensors=n, num_targets=m)
        for v, cfg in _COV_VERSIONS.items()
        for n in range(2, 6)
        for m in range(1, 11)
    },
    **{
        f"foraging-{n}-v{v}": functools.partial(foraging.Foraging, cfg, num_robots=n)
        for v, cfg in _FORAGE_VERSIONS.items()
        for n in _ROBOT_COUNTS
    },
    # A small scene for quick learning checks (foraging.config_small).
    **{
        f"foraging-small-{n}-v1": functools.partial(foraging.Foraging, foraging.config_small, num_robots=n)
        for n in range(2, 5)
    },
    **{
        f"foraging-hetero-{n}-v1": functools.partial(
            foraging.Foraging, foraging.default_config, num_robots=n, team=teams.haulers_then_scouts(n)
        )
        for n in _ROBOT_COUNTS
    },
}


def _versions() -> dict[str, list[int]]:
    """Unversioned name -> its versions, in order."""
    versions: dict[str, list[int]] = {}
    for tid in TASKS:
        base, _, v = tid.rpartition("-v")
        versions.setdefault(base, []).append(int(v))
    return {base: sorted(vs) for base, vs in versions.items()}


VERSIONS = _versions()
ALIASES = {base: f"{base}-v{vs[-1]}" for base, vs in VERSIONS.items()}
"""Unversioned name -> its latest versioned id."""


def registered_tasks() -> list[str]:
    """Every versioned task id."""
    return sorted(TASKS)


def resolve(name: str) -> str:
    """The versioned id for `name` (itself, or the latest version of an alias)."""
    if name in TASKS:
        return name
    if name in ALIASES:
        return ALIASES[name]
    raise ValueError(f"unknown task name {name!r}; {_hint(name)} (see registered_tasks())")


def _shape(base: str) -> str:
    """A name's form, its numbers as `#`: "coverage-2x5" -> "coverage-#x#"."""
    return re.sub(r"\d+", "#", base)


def _span(values: set[int]) -> str:
    lo, hi = min(values), max(values)
    return f"{lo}..{hi}" if len(values) == hi - lo + 1 else ",".join(map(str, sorted(values)))


def _hint(name: str) -> str:
    """What was meant, for a name that is not registered: the versions of a
    known task, the numbers a known form of name takes, or close spellings."""
    base, sep, version = name.rpartition("-v")
    if not (sep and version.isdigit()):
        base = name
    if base in VERSIONS:
        return f"{base!r} has versions {', '.join(f'v{v}' for v in VERSIONS[base])}"
    shape = _shape(base)
    numbers = [tuple(map(int, re.findall(r"\d+", b))) for b in ALIASES if _shape(b) == shape]
    if numbers:
        head, *tails = shape.split("#")
        spans = (_span({n[i] for n in numbers}) for i in range(len(tails)))
        return "the registered names of that form are " + head + "".join(f"{{{s}}}{t}" for s, t in zip(spans, tails))
    close = difflib.get_close_matches(name, list(TASKS) + list(ALIASES), n=3)
    return f"did you mean {close}?" if close else "no registered name is close"


def default_backend() -> str:
    """The faster backend here: MJX on an accelerator, the C engine on CPU
    (see benchmarks/RESULTS.md for the measured ratio)."""
    return "native" if jax.default_backend() == "cpu" else "mjx"


def _as_field(task: str, field: str, default, value):
    """An override in its field's own type: lists as tuples (JSON from the
    command line has no tuples), a nested config whole or as a dict of the
    fields to change."""
    value = _tuples(value)
    if not dataclasses.is_dataclass(default):
        return value
    if isinstance(value, dict):
        names = {f.name for f in dataclasses.fields(default)}
        if not set(value) <= names:
            raise ValueError(
                f"bad override {field!r} for task {task!r}: {sorted(set(value) - names)} not among "
                f"the {type(default).__name__} fields {sorted(names)}"
            )
        return dataclasses.replace(default, **value)
    if not isinstance(value, type(default)):
        raise ValueError(
            f"bad override {field!r} for task {task!r}: expected a {type(default).__name__} "
            f"or a dict of its fields, got {value!r}"
        )
    return value


def _tuples(value):
    if isinstance(value, list | tuple):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


def make(name: str, backend: str = "auto", **overrides) -> core.MultiAgentEnv:
    """Builds a registered task. `backend` is "native" (MuJoCo's C engine on
    CPU threads), "mjx", or "auto" (`default_backend()`)."""
    name = resolve(name)
    part = TASKS[name]
    env_cls, default_config = part.func, part.args[0]
    cfg = default_config()
    fields = {f.name for f in dataclasses.fields(cfg)}
    for k in overrides:
        if k not in fields:
            raise ValueError(f"bad override {k!r} for task {name!r}: config fields are {sorted(fields)}")
    merged = {**part.keywords, **{k: _as_field(name, k, getattr(cfg, k), v) for k, v in overrides.items()}}
    try:
        cfg = dataclasses.replace(cfg, **merged)
    except TypeError as e:
        raise ValueError(f"bad override for task {name!r}: {e}") from e
    return env_cls(cfg, backend=default_backend() if backend == "auto" else backend)
