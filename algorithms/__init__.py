"""Learners: one file per algorithm, shared parts beside them.

`ALGORITHMS[name]` is the algorithm's module; each module has a frozen
`Config` dataclass and `make_learner(config, env) -> Learner` (see base.py).
"""

from __future__ import annotations

import ast
import importlib

# name -> module under algorithms/
ALGORITHMS = {
    "iql": "iql",
    "hmaac": "hmaac",
    "qmix": "qmix",
    "rps": "rps",
    "mappo": "mappo",
    "ippo": "ippo",
    "coma": "coma",
    "maac": "maac",
    "hitmac": "hitmac",
}


def get(name: str):
    """The module of algorithm `name`, with a clear error for unknown names."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algo {name!r}: expected one of {sorted(ALGORITHMS)}")
    return importlib.import_module(f"algorithms.{ALGORITHMS[name]}")


def parse_overrides(items) -> dict:
    """Config overrides from `field=value` strings, as the scripts under benchmarks/ and
    experiments/ take them: each value a Python literal (`10`, `1e-3`, `(64, 64)`, `True`),
    else the bare string (`value_input=local`). Raises ValueError naming the bad item."""
    out = {}
    for item in items:
        field, sep, raw = item.partition("=")
        if not sep or not field:
            raise ValueError(f"config override: expected field=value, got {item!r}")
        try:
            out[field] = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            out[field] = raw
    return out
