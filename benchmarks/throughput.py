"""Agent-steps per second of each task family on both physics backends, next
to the physical limit of the machine and the 2-D peers.

    python benchmarks/throughput.py                                   # default grid (about 25 min)
    python benchmarks/throughput.py --families navigation --n 6 --batches 64 --backends native --peers
    python benchmarks/throughput.py --markdown /tmp/table.md          # also write the table
    python benchmarks/throughput.py --families navigation --n 6 --versions 0 1 --batches 64 256 \
        --backends native --peers vmas                                # v0 against v1, VMAS in the same run

One env step is one agent step (`ctrl_dt` 0.1 s = `n_substeps` physics
steps); agent-steps/s = env steps/s * num_agents. Each row times
`jax.jit` of a `lax.scan` over `--steps` steps of `jax.vmap(env.step)` with
random valid actions, best of `--repeats` calls; compile time is reported
apart. Each time is taken as wall time and as this process's CPU time (all
threads): on a shared machine the first follows the load, the second much
less. The `raw` columns are the physical limit: one bare `mujoco.rollout`
of the same compiled model (`env.mj_model`) over the same number of physics
steps, on all cores, without task logic, timed between the env's calls.
Native rows give native/raw, MJX rows MJX/native.

Every row also gives the model's cost: contacts and constraint rows per
physics step and the CPU time of one physics step (this thread's CPU time,
microseconds; MuJoCo's own timers are wall time and follow the load), from a
single `mj_step` loop over the same random drive, and the 1-minute load
average when the row was measured. `--versions 0 1` measures each scene at
both task versions (`navigation-6-v0`, `navigation-6-v1`).

Coverage exists as coverage-Nx5 for N in 2..5 only: each N is measured on
the nearest valid sensor count (so N = 6 and 15 both run coverage-5x5, once).

Peers, in the same run: VMAS's navigation scenario (torch, CPU) and
JaxMARL's MPE simple_spread (jit + vmap), with N agents (and N landmarks),
random discrete actions, one step = one 0.1 s MPE step. Install them as
benchmarks/RESULTS.md says; a peer that cannot run prints why in its row.
"""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import os
import platform
import sys
import time
import traceback

import jax
import mujoco
import numpy as np
import tyro
from mujoco import rollout

import mamujoco_tasks as mt
from mamujoco_tasks import registry
from mamujoco_tasks.physics import rollout_chunk

FAMILIES = ("navigation", "foraging", "coverage")
COVERAGE_SENSORS = range(2, 6)
COVERAGE_TARGETS = 5


@dataclasses.dataclass(frozen=True)
class Args:
    families: tuple[str, ...] = FAMILIES
    """Task families to measure; a family that is not registered is reported as skipped."""
    n: tuple[int, ...] = (3, 6, 15)
    versions: tuple[int, ...] = (1,)
    """Task versions to measure (`--versions 0 1` for v0 against v1)."""
    """Team sizes (robots; sensors for coverage, taken to the nearest of 2..5)."""
    batches: tuple[int, ...] = (1, 16, 64, 256)
    """Env batch sizes (the `jax.vmap` axis)."""
    backends: tuple[str, ...] = ("native", "mjx")
    """Physics backends to measure."""
    mjx_n: tuple[int, ...] = (6,)
    """Team sizes measured on MJX. MJX on CPU compiles for about a minute per scene and batch
    shape and its throughput barely depends on the batch, so its grid is reduced by default;
    pass `--mjx-n 3 6 15 --mjx-batches 1 16 64 256` for all of it."""
    mjx_batches: tuple[int, ...] = (16, 64)
    """Batch sizes measured on MJX."""
    steps: int = 10
    """Agent steps per timed call (one jitted `lax.scan`)."""
    repeats: int = 3
    """Timed calls per row; the fastest counts (other processes may share the machine)."""
    raw: bool = True
    """Measure the bare-rollout limit beside each native row."""
    check_actions: bool = True
    """The env's own action check (its default); `--no-check-actions` measures without it."""
    peers: tuple[str, ...] = ("vmas", "jaxmarl")
    """2-D peers to measure at the same team sizes and batches (`--peers` alone for none)."""
    markdown: str | None = None
    """Also write the table (with the command, date and machine) to this markdown file."""
    seed: int = 0


@dataclasses.dataclass
class Row:
    family: str
    scene: str
    agents: int | str
    backend: str
    batch: int | str
    compile_s: float = float("nan")
    agent_steps_per_s: float = float("nan")
    agent_steps_per_cpu_s: float = float("nan")
    raw_agent_steps_per_s: float = float("nan")
    raw_agent_steps_per_cpu_s: float = float("nan")
    ratio: str = ""
    contacts: float = float("nan")
    efc_rows: float = float("nan")
    phys_step_us: float = float("nan")
    load: float = float("nan")
    note: str = ""


def scene_name(family: str, n: int, version: int) -> tuple[str, str]:
    """(versioned task id, note) for team size `n` of `family`."""
    if family == "coverage":
        k = min(max(n, COVERAGE_SENSORS.start), COVERAGE_SENSORS.stop - 1)
        note = "" if k == n else f"N={n} measured as {k} sensors (coverage-Nx5 has N in 2..5)"
        return f"coverage-{k}x{COVERAGE_TARGETS}-v{version}", note
    return f"{family}-{n}-v{version}", ""


def model_cost(env, states, steps: int, seed: int) -> tuple[float, float, float]:
    """(contacts, constraint rows, CPU us of this thread) per physics step,
    averaged over `steps` agent steps of random controls from the first state
    of `states`, on one thread. Contacts count every contact MuJoCo reports,
    the bumpers' distance-only ones (inside the sensing gap) included."""
    m = env.mj_model
    d = mujoco.MjData(m)
    ph = states.physics
    d.qpos[:], d.qvel[:] = np.asarray(ph.qpos[0], np.float64), np.asarray(ph.qvel[0], np.float64)
    rng = np.random.default_rng(seed)
    lo, hi = np.where(m.actuator_ctrllimited[:, None], m.actuator_ctrlrange, 0.0).T
    ncon = nefc = 0
    t0 = time.thread_time()
    for _ in range(steps):
        d.ctrl[:] = rng.uniform(lo, hi)
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)
            ncon, nefc = ncon + d.ncon, nefc + d.nefc
    n = steps * env.n_substeps
    return ncon / n, nefc / n, (time.thread_time() - t0) / n * 1e6


def timed(f, *args) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process over all its threads) of `f(*args)`.
    On a shared machine the wall time depends on the load; the CPU time much less."""
    w, c = time.perf_counter(), time.process_time()
    jax.block_until_ready(f(*args))
    return time.perf_counter() - w, time.process_time() - c


class Best:
    """The fastest wall and CPU time over repeats."""

    def __init__(self):
        self.wall = self.cpu = float("inf")

    def add(self, wall_cpu: tuple[float, float]) -> None:
        self.wall, self.cpu = min(self.wall, wall_cpu[0]), min(self.cpu, wall_cpu[1])


# -- our tasks -------------------------------------------------------------
def _initial_states(name: str, batch: int, seed: int):
    # Reset on the native backend whatever backend is measured: `State` has
    # the same layout on both, and it spares an MJX forward compile per batch.
    env = mt.make(name, backend="native")
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(seed), batch))


def scan_steps(env, batch: int, steps: int):
    step = jax.vmap(env.step)

    def run(states, key):
        def body(s, k):
            actions = jax.random.randint(k, (batch, env.num_agents), 0, env.action_size)
            return step(s, actions), None

        return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

    return jax.jit(run)


def _raw_limit(env, states, steps: int, seed: int):
    """A function timing one bare rollout of `batch x steps * n_substeps` physics
    steps of `env.mj_model` from `states`, on all cores, controls drawn within
    the actuators' ranges and held for each agent step, in the native
    backend's chunks."""
    m = env.mj_model
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    pool = rollout.Rollout(nthread=nthread)
    ph = states.physics
    batch = ph.time.shape[0]
    init = np.concatenate(
        [np.asarray(ph.time, np.float64)[:, None]] + [np.asarray(x, np.float64) for x in (ph.qpos, ph.qvel, ph.act)],
        axis=1,
    )
    rng = np.random.default_rng(seed)
    lo, hi = np.where(m.actuator_ctrllimited[:, None], m.actuator_ctrlrange, 0.0).T
    ctrl = rng.uniform(lo, hi, (batch, steps, m.nu)).repeat(env.n_substeps, axis=1)

    def raw():
        return pool.rollout(
            m, datas, init, ctrl, initial_warmstart=np.zeros((batch, m.nv)), chunk_size=rollout_chunk(batch, nthread)
        )

    raw()
    return raw


def measure_task(family: str, name: str, note: str, backend: str, batch: int, a: Args) -> Row:
    env = mt.make(name, backend=backend, check_actions=a.check_actions)
    row = Row(family, registry.resolve(name), env.num_agents, backend, batch, note=note)
    states = _initial_states(name, batch, a.seed)
    run = scan_steps(env, batch, a.steps)
    t0 = time.perf_counter()
    compiled = run.lower(states, jax.random.key(1)).compile()
    row.compile_s = time.perf_counter() - t0
    states = jax.block_until_ready(compiled(states, jax.random.key(2)))
    row.contacts, row.efc_rows, row.phys_step_us = model_cost(env, states, max(a.steps, 20), a.seed)
    row.load = os.getloadavg()[0]
    raw = _raw_limit(env, states, a.steps, a.seed) if a.raw and backend == "native" else None
    best, best_raw = Best(), Best()
    for r in range(a.repeats):  # interleaved, so both see the same machine load
        best.add(timed(compiled, states, jax.random.key(3 + r)))
        if raw is not None:
            best_raw.add(timed(raw))
    work = batch * a.steps * env.num_agents
    row.agent_steps_per_s, row.agent_steps_per_cpu_s = work / best.wall, work / best.cpu
    if raw is not None:
        row.raw_agent_steps_per_s, row.raw_agent_steps_per_cpu_s = work / best_raw.wall, work / best_raw.cpu
        row.ratio = f"native/raw {best_raw.wall / best.wall:.2f} wall, {best_raw.cpu / best.cpu:.2f} CPU"
    if not bool(np.all(np.isfinite(np.asarray(states.obs)))):
        row.note = (row.note + "; " if row.note else "") + "non-finite obs"
    return row


# -- peers -------------------------------------------------------------------
def measure_vmas(n: int, batch: int, a: Args) -> Row:
    import torch
    import vmas

    torch.set_num_threads(os.cpu_count() or 1)
    row = Row("peer", "VMAS navigation (torch CPU)", n, f"vmas {vmas.__version__}", batch)
    t0 = time.perf_counter()
    env = vmas.make_env("navigation", num_envs=batch, device="cpu", continuous_actions=False, n_agents=n, seed=a.seed)
    env.reset()
    gen = torch.Generator().manual_seed(a.seed)
    actions = [[torch.randint(0, sp.n, (batch,), generator=gen) for sp in env.action_space] for _ in range(a.steps)]
    env.step(actions[0])
    row.compile_s = time.perf_counter() - t0  # construction and first step (no compilation)

    def run():
        for act in actions:
            env.step(act)

    best = Best()
    for _ in range(a.repeats):
        best.add(timed(run))
    row.agent_steps_per_s, row.agent_steps_per_cpu_s = batch * a.steps * n / best.wall, batch * a.steps * n / best.cpu
    row.load = os.getloadavg()[0]
    row.note = "lidar sensors on (scenario default); continuing episodes, no auto-reset"
    return row


def measure_jaxmarl(n: int, batch: int, a: Args) -> Row:
    import jaxmarl

    env = jaxmarl.make("MPE_simple_spread_v3", num_agents=n, num_landmarks=n)
    row = Row("peer", "JaxMARL MPE simple_spread (jit+vmap)", n, "jaxmarl", batch)
    step = jax.vmap(env.step)

    def run(states, key):
        def body(s, k):
            k_act, k_step = jax.random.split(k)
            ka = jax.random.split(k_act, env.num_agents)
            actions = {
                ag: jax.random.randint(ka[i], (batch,), 0, env.action_space(ag).n) for i, ag in enumerate(env.agents)
            }
            _, s, *_ = step(jax.random.split(k_step, batch), s, actions)
            return s, None

        return jax.lax.scan(body, states, jax.random.split(key, a.steps))[0]

    _, states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(a.seed), batch))
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(states, jax.random.key(1)).compile()
    row.compile_s = time.perf_counter() - t0
    states = jax.block_until_ready(compiled(states, jax.random.key(2)))
    best = Best()
    for r in range(a.repeats):
        best.add(timed(compiled, states, jax.random.key(3 + r)))
    row.agent_steps_per_s, row.agent_steps_per_cpu_s = batch * a.steps * n / best.wall, batch * a.steps * n / best.cpu
    row.load = os.getloadavg()[0]
    row.note = "auto-resetting step"
    return row


PEERS = {"vmas": measure_vmas, "jaxmarl": measure_jaxmarl}


# -- the grid ----------------------------------------------------------------
def _failed(row: Row, e: BaseException) -> Row:
    row.note = f"could not run: {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}"
    return row


def rows(a: Args):
    """Yields one `Row` per measurement, in table order."""
    for family in a.families:
        if family not in FAMILIES:
            raise ValueError(f"families: {family!r} is not one of {FAMILIES}")
    for backend in a.backends:
        if backend not in ("native", "mjx"):
            raise ValueError(f"backends: {backend!r} is not 'native' or 'mjx'")
    for peer in a.peers:
        if peer not in PEERS:
            raise ValueError(f"peers: {peer!r} is not one of {sorted(PEERS)}")
    for v in a.versions:
        if v < 0:
            raise ValueError(f"versions: expected task versions >= 0, got {v}")
    for family in a.families:
        seen = set()
        for n, v in itertools.product(a.n, a.versions):
            name, note = scene_name(family, n, v)
            if name in seen:
                continue
            seen.add(name)
            if name not in registry.TASKS:
                yield Row(family, name, "", "", "", note=f"skipped: {name} is not registered")
                continue
            for backend in a.backends:
                if backend == "mjx" and n not in a.mjx_n:
                    continue
                batches = a.mjx_batches if backend == "mjx" else a.batches
                for batch in batches:
                    try:
                        yield measure_task(family, name, note, backend, batch, a)
                    except Exception as e:  # a broken scene must not hide the rest of the table
                        traceback.print_exc(file=sys.stderr)
                        yield _failed(Row(family, name, "", backend, batch), e)
    for peer in a.peers:
        for n in a.n:
            for batch in a.batches:
                try:
                    yield PEERS[peer](n, batch, a)
                except Exception as e:
                    yield _failed(Row("peer", peer, n, peer, batch), e)


HEADER = (
    "| family | scene | agents | backend | batch | compile s | agent-steps/s | per CPU-s "
    "| raw agent-steps/s | raw per CPU-s | ratio | contacts | efc rows | phys step CPU us | load 1 min | note |"
)


def _fmt(x: float, digits: int = 0) -> str:
    return "" if x != x else f"{x:,.{digits}f}"


def format_row(r: Row) -> str:
    cells = [
        r.family,
        r.scene,
        str(r.agents),
        r.backend,
        str(r.batch),
        _fmt(r.compile_s, 1),
        _fmt(r.agent_steps_per_s),
        _fmt(r.agent_steps_per_cpu_s),
        _fmt(r.raw_agent_steps_per_s),
        _fmt(r.raw_agent_steps_per_cpu_s),
        r.ratio,
        _fmt(r.contacts, 1),
        _fmt(r.efc_rows, 1),
        _fmt(r.phys_step_us, 1),
        _fmt(r.load, 1),
        r.note,
    ]
    return "| " + " | ".join(cells) + " |"


def add_mjx_ratio(r: Row, table: list[Row]) -> None:
    """An MJX row gets MJX/native at the same scene and batch, where measured."""
    for n in table:
        if r.backend == "mjx" and n.backend == "native" and (n.scene, n.batch) == (r.scene, r.batch):
            r.ratio = (
                f"mjx/native {r.agent_steps_per_s / n.agent_steps_per_s:.3f} wall, "
                f"{r.agent_steps_per_cpu_s / n.agent_steps_per_cpu_s:.3f} CPU"
            )


def machine() -> str:
    return (
        f"{platform.node() or 'host'}: {os.cpu_count()} CPU cores, {platform.machine()}, "
        f"jax {jax.__version__} ({jax.default_backend()}), mujoco {mujoco.__version__}"
    )


def main(a: Args) -> list[Row]:
    command = "python benchmarks/throughput.py " + " ".join(sys.argv[1:])
    load0, started = os.getloadavg(), datetime.datetime.now()
    print(f"# {command}\n# {started:%Y-%m-%d %H:%M}  {machine()}")
    print(f"# {a.steps} agent steps per timed call, best of {a.repeats}; load average at start {load0[0]:.1f}")
    print(HEADER)
    print("|" + "---|" * HEADER.count(" | ") + "---|")
    table = []
    for r in rows(a):
        add_mjx_ratio(r, table)
        table.append(r)
        print(format_row(r), flush=True)
    load1 = os.getloadavg()
    print(f"# load average (1 min) at start {load0[0]:.1f}, at end {load1[0]:.1f} on {os.cpu_count()} cores")
    if a.markdown:
        lines = [
            f"Command: `{command}`",
            "",
            f"Measured {started:%Y-%m-%d %H:%M} to {datetime.datetime.now():%H:%M} on {machine()}; "
            f"load average {load0[0]:.1f} at start and {load1[0]:.1f} at end "
            f"({'shared with other processes' if max(load0[0], load1[0]) > 1.5 else 'otherwise idle'}).",
            f"{a.steps} agent steps per timed call, best of {a.repeats}. MJX grid: N in {list(a.mjx_n)}, "
            f"batches {list(a.mjx_batches)}.",
            "",
            HEADER,
            "|" + "---|" * HEADER.count(" | ") + "---|",
            *[format_row(r) for r in table],
            "",
        ]
        with open(a.markdown, "w") as f:
            f.write("\n".join(lines))
    return table


if __name__ == "__main__":
    main(tyro.cli(Args))
