"""Task names -> constructors, as a literal dict of partials.

`make("navigation-6", backend="mjx", episode_length=50)` builds the task
with those config overrides; nested config fields are dataclasses and can be
given whole (`scales=Scales(...)`).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools

from mamujoco_tasks import core, navigation

_ROBOT_COUNTS = range(2, 16)

TASKS = {
    **{
        f"navigation-{n}": functools.partial(navigation.Navigation, navigation.default_config, num_robots=n)
        for n in _ROBOT_COUNTS
    },
}


def registered_tasks() -> list[str]:
    return sorted(TASKS)


def make(name: str, backend: str = "native", **overrides) -> core.MultiAgentEnv:
    """Builds a registered task. `backend` is "native" (MuJoCo C on CPU
    threads, the default on CPU) or "mjx"."""
    if name not in TASKS:
        close = difflib.get_close_matches(name, TASKS, n=3)
        hint = f"; did you mean {close}?" if close else ""
        raise ValueError(f"unknown task name {name!r}{hint} (see registered_tasks())")
    part = TASKS[name]
    env_cls, default_config = part.func, part.args[0]
    cfg = default_config()
    fields = {f.name for f in dataclasses.fields(cfg)}
    for k in overrides:
        if k not in fields:
            raise ValueError(f"bad override {k!r} for task {name!r}: config fields are {sorted(fields)}")
    merged = {**part.keywords, **overrides}
    try:
        cfg = dataclasses.replace(cfg, **merged)
    except TypeError as e:
        raise ValueError(f"bad override for task {name!r}: {e}") from e
    return env_cls(cfg, backend=backend)
