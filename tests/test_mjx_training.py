"""A learner trains on the MJX backend (the one `auto` picks on an
accelerator) as it does on the C engine: same seed, same iterations, the same
parameters to float32 rounding.

train.py's init and chunk loop (`common.chunk_runner`) for one seed.
IQL's first iterations act almost uniformly at random (epsilon starts at 1),
so both backends collect the same actions, and their transitions differ only
by MJX's float32 physics (tests/test_cross_backend.py bounds that). Its
updates start after 8 env steps, so the comparison covers replay, the TD
loss and Adam as well as collection. Measured on the 2-core machine
(2026-12-24): after 12 iterations the parameters had moved 9.0e-3 from their
initial values on both backends and were 4.0e-7 apart; with the coverage
reward scaled by 1.05 on the C engine's side only, 4.1e-3 apart, 41 times
the bound.

Both runs share one subprocess with a timeout, as tests/test_mjx_batch.py's
do, since a jitted, vmapped MJX step on CPU can deadlock
(benchmarks/RESULTS.md, the MJX section).
"""

import json
import subprocess
import sys

import numpy as np

ITERATIONS = 12
PARAM_TOL = 1e-4  # the two runs' largest parameter difference
MOVED_MIN = 1e-3  # the updates moved the parameters, so the comparison says something
TIMEOUT_S = 600  # compiling MJX inside the learner's loop: about 25 s here, more on a loaded machine

_CHILD = r"""
import json, sys
import jax, numpy as np
import mamujoco_tasks as mt
from algorithms import common, iql

iterations = int(sys.argv[1])
for backend in ("mjx", "native"):
    env = mt.make("navigation-2", backend=backend)
    cfg = iql.Config(num_envs=2, batch_size=8, buffer_size=64, learning_starts=8, updates_per_iteration=1, lr=1e-3)
    learner = iql.make_learner(cfg, env)
    start = jax.jit(jax.vmap(learner.init))(common.seed_keys((0,))[0])  # train.py's init and loop, one seed
    end, metrics = jax.block_until_ready(common.chunk_runner(learner)(start, iterations))
    p0, p1 = (jax.tree.leaves(learner.policy_params(r)) for r in (start, end))
    print(json.dumps({
        "backend": backend,
        "params": [np.asarray(x, np.float64).ravel().tolist() for x in p1],
        "moved": max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(p0, p1)),
        "metrics": {k: np.asarray(v, np.float64).tolist() for k, v in metrics.items()},
        "physics_failure": int(np.asarray(end.env_state.info["physics_failure"]).sum()),
    }), flush=True)
"""


def test_iql_trains_on_mjx_as_on_the_c_engine():
    cmd = [sys.executable, "-c", _CHILD, str(ITERATIONS)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else e.stdout or ""
        done = [json.loads(x)["backend"] for x in out.splitlines() if x.startswith("{")]
        raise AssertionError(
            f"IQL's iterations did not return within {TIMEOUT_S} s (finished: {done}; "
            "see benchmarks/RESULTS.md, the MJX section)"
        ) from None
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = {r["backend"]: r for r in (json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{"))}
    assert set(runs) == {"mjx", "native"}, proc.stdout[-2000:]
    mjx, native = runs["mjx"], runs["native"]
    for r in (mjx, native):
        assert r["moved"] > MOVED_MIN, r["moved"]
        assert all(np.isfinite(v).all() for v in r["metrics"].values()), r["metrics"]
        assert r["physics_failure"] == 0
    diff = max(np.abs(np.array(a) - np.array(b)).max() for a, b in zip(mjx["params"], native["params"]))
    assert diff < PARAM_TOL, f"after {ITERATIONS} iterations the parameters are {diff:.2e} apart"
    for k in ("train/loss", "train/q_mean", "train/epsilon"):
        np.testing.assert_allclose(mjx["metrics"][k], native["metrics"][k], rtol=1e-3, atol=1e-5, err_msg=k)
