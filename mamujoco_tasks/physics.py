"""Two physics backends behind one pure, jittable interface.

Both load the same compiled `mujoco.MjModel` (MJX with the sparse Jacobian
layout, whatever the scene chose for the C engine):

- `MjxBackend` steps `mujoco.mjx` (pure JAX, jit/vmap end to end).
- `NativeBackend` steps MuJoCo's C engine on CPU threads with
  `mujoco.rollout.Rollout`, called through `jax.pure_callback` so the jitted
  training code is the same for both. Under `jax.vmap` the callback receives
  the whole batch at once (`vmap_method="broadcast_all"`) and the rollout
  spreads it over the threads.

The physics state that travels in the env `State` is the same for both:
`Physics(time, qpos, qvel, act, sensordata)`. Each agent step starts the
constraint solver cold (zero warm start) on both backends, so a step is a
pure function of that state and the controls.

Contact distances: MuJoCo (4.x) detects a contact when `dist < margin + gap`
and applies force only when `dist < margin`. Bumper pairs use `margin=0,
gap=sense_range`, so their distance is reported before they touch. The C
engine reports it through contact sensors (`[found, dist]`); MJX's contact
sensor counts only force-bearing contacts, so the MJX backend reads the same
two numbers from `mjx.Data.contact` (the pairs' fixed contact slots).
"""

from __future__ import annotations

import copy
import functools
import os
import threading
from collections.abc import Callable
from typing import Protocol

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx, rollout


@struct.dataclass
class Physics:
    """Physics state of one scene, identical in layout on both backends."""

    time: jax.Array  # []
    qpos: jax.Array  # [nq]
    qvel: jax.Array  # [nv]
    act: jax.Array  # [na]
    sensordata: jax.Array  # [nsensordata]; contact sensors hold [found, dist]


Check = tuple[Callable[[np.ndarray], None], jax.Array]
"""`(fn, x)`: a host-side check that `step` runs on `x` (as numpy) before the
physics; it raises to stop the step. Used for the action values."""


class Backend(Protocol):
    name: str
    mj_model: mujoco.MjModel
    n_substeps: int

    def forward(self, physics: Physics) -> Physics: ...

    def step(self, physics: Physics, ctrl: jax.Array, check: Check | None = None) -> Physics: ...


def _contact_sensors(m: mujoco.MjModel) -> list[tuple[int, int, int, float]]:
    """(sensor adr, geom1, geom2, detection range) of each geom-geom contact sensor."""
    out = []
    for i in range(m.nsensor):
        if m.sensor_type[i] != mujoco.mjtSensor.mjSENS_CONTACT:
            continue
        g1, g2 = int(m.sensor_objid[i]), int(m.sensor_refid[i])
        reach = 0.0
        for p in range(m.npair):
            if {int(m.pair_geom1[p]), int(m.pair_geom2[p])} == {g1, g2}:
                reach = float(m.pair_margin[p] + m.pair_gap[p])
        out.append((int(m.sensor_adr[i]), g1, g2, reach))
    return out


def _check_state_layout(m: mujoco.MjModel) -> None:
    full = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if full != 1 + m.nq + m.nv + m.na:
        raise ValueError(
            "scene has history, plugin or plastic state; the backends carry only "
            f"time, qpos, qvel and act (full physics state {full} != {1 + m.nq + m.nv + m.na})"
        )


def _mjx_contact_geoms(m: mujoco.MjModel) -> np.ndarray:
    """The `[ncon, 2]` geom ids of MJX's contact slots, in the order that
    `mjx._src.collision_driver.collision` writes them (grouped by condim, then
    by collision function, each pair repeated `ncon` times)."""
    from mujoco.mjx._src import collision_driver as cd

    groups = cd._geom_groups(m)
    rows = []
    for condim in sorted({k.condim for k in groups}):
        for key, geoms in groups.items():
            if key.condim != condim:
                continue
            ncon = cd._COLLISION_FUNC[key.types].ncon
            rows.extend(np.repeat(np.array(geoms)[:, :2], ncon, axis=0))
    return np.array(rows).reshape(-1, 2)


class MjxBackend:
    """`mujoco.mjx` on the default JAX device."""

    name = "mjx"

    def __init__(self, mj_model: mujoco.MjModel, n_substeps: int):
        _check_state_layout(mj_model)
        self.mj_model = mj_model
        self.n_substeps = n_substeps
        # MJX steps the sparse Jacobian whatever layout the scene chose for the
        # C engine (the layout moves results by rounding only): with the dense
        # one, vmapped MJX steps race in jaxlib's batched LAPACK Cholesky and
        # can deadlock (tests/test_mjx_batch.py).
        self.put_source = copy.copy(mj_model)
        self.put_source.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
        self.mjx_model = mjx.put_model(self.put_source)
        sensors = _contact_sensors(mj_model)
        # Contact slots are fixed when the model is put: find each sensor's slot.
        geom = _mjx_contact_geoms(mj_model)
        self._sensor_adr = np.array([s[0] for s in sensors], dtype=np.int32)
        self._reach = np.array([s[3] for s in sensors], dtype=np.float32)
        slots = []
        for _, g1, g2, _ in sensors:
            match = np.where(((geom[:, 0] == g1) & (geom[:, 1] == g2)) | ((geom[:, 0] == g2) & (geom[:, 1] == g1)))[0]
            if len(match) == 0:
                raise ValueError(f"no MJX contact slot for contact sensor geoms {g1}, {g2}")
            slots.append(match[0])  # sphere-sphere pairs have exactly one slot
        self._slot = np.array(slots, dtype=np.int32)

    def _to_data(self, physics: Physics) -> mjx.Data:
        d = mjx.make_data(self.mjx_model)
        return d.replace(time=physics.time, qpos=physics.qpos, qvel=physics.qvel, act=physics.act)

    def _readout(self, d: mjx.Data) -> Physics:
        sensordata = d.sensordata
        if len(self._slot):
            dist = d._impl.contact.dist[self._slot]
            found = dist < self._reach
            sensordata = sensordata.at[self._sensor_adr].set(found.astype(sensordata.dtype))
            sensordata = sensordata.at[self._sensor_adr + 1].set(jnp.where(found, dist, 0.0))
        return Physics(time=d.time, qpos=d.qpos, qvel=d.qvel, act=d.act, sensordata=sensordata)

    def forward(self, physics: Physics) -> Physics:
        return self._readout(mjx.forward(self.mjx_model, self._to_data(physics)))

    def step(self, physics: Physics, ctrl: jax.Array, check: Check | None = None) -> Physics:
        if check is not None:
            # One host call per (batched) step that passes the controls
            # through, so the check stays in the graph.
            ctrl = jax.pure_callback(
                functools.partial(_checked_passthrough, check[0]),
                jax.ShapeDtypeStruct(ctrl.shape, ctrl.dtype),
                ctrl,
                check[1],
                vmap_method="broadcast_all",
            )
        d = self._to_data(physics).replace(ctrl=ctrl)

        def substep(d, _):
            return mjx.step(self.mjx_model, d), None

        d, _ = jax.lax.scan(substep, d, None, length=self.n_substeps)
        return self._readout(d)


def rollout_chunk(nbatch: int, nthread: int) -> int:
    """`mujoco.rollout`'s chunk size: two chunks per thread. Measured on
    navigation-6-v1 with 2 threads (benchmarks/RESULTS.md): 7 % faster than
    the default (`nbatch / (10 * nthread)`) at batch 64, 10 % at 16, the same
    within noise at 256."""
    return max(1, nbatch // (2 * nthread))


def _checked_passthrough(check_fn, ctrl, x):
    check_fn(x)
    return np.asarray(ctrl)


def _can_skip_early_sensors(m: mujoco.MjModel) -> bool:
    """Whether the physics steps before an agent step's last can skip the
    sensors without changing the result (see `NativeBackend.__init__`)."""
    return m.nsensor > 0 and bool(m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_WARMSTART)


class NativeBackend:
    """MuJoCo's C engine on `nthread` CPU threads via `mujoco.rollout`."""

    name = "native"

    def __init__(self, mj_model: mujoco.MjModel, n_substeps: int, nthread: int | None = None):
        _check_state_layout(mj_model)
        self.mj_model = mj_model
        self.n_substeps = n_substeps
        self.nthread = nthread or os.cpu_count() or 1
        self._datas = [mujoco.MjData(mj_model) for _ in range(self.nthread)]
        self._rollout = rollout.Rollout(nthread=self.nthread)
        # MuJoCo's rollout thread pool and the MjData above are not thread-safe:
        # two host calls at once (two Python threads stepping one env, or two
        # programs JAX runs at once) crashed in `_rollout` with a segfault.
        # The lock makes them take turns; uncontended it costs well under a
        # microsecond of a step's milliseconds.
        self._lock = threading.Lock()
        # Only the last physics step's sensors reach `Physics`, and contact
        # sensors are not free (22 of navigation-15's 94 us per step: each of
        # the 105 bumper sensors scans every contact). Without a warm start no
        # step carries anything but the state into the next, so the steps
        # before the last can run on a copy with sensors disabled, with a
        # bit-identical result. With a warm start (v0) the split would restart
        # the last step's solver cold, so those scenes run in one piece.
        self._quiet = None
        if _can_skip_early_sensors(mj_model) and n_substeps > 1:
            self._quiet = copy.copy(mj_model)
            self._quiet.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
        m = mj_model
        self._nstate = 1 + m.nq + m.nv + m.na

    # The callback carries one packed float32 state `[time, qpos, qvel, act]`
    # in and `[state, sensordata]` out: each array through `pure_callback`
    # costs a conversion both ways (five in and five out cost about 0.08 ms
    # more per batch-64 call than one, benchmarks/RESULTS.md).
    def _pack(self, physics: Physics) -> jax.Array:
        return jnp.concatenate([physics.time[None], physics.qpos, physics.qvel, physics.act]).astype(jnp.float32)

    def _unpack(self, out: jax.Array) -> Physics:
        m = self.mj_model
        i = np.cumsum([1, m.nq, m.nv, m.na])
        return Physics(
            time=out[0], qpos=out[1 : i[1]], qvel=out[i[1] : i[2]], act=out[i[2] : i[3]], sensordata=out[i[3] :]
        )

    def _out_shape(self) -> jax.ShapeDtypeStruct:
        return jax.ShapeDtypeStruct((self._nstate + self.mj_model.nsensordata,), jnp.float32)

    def _host_step(self, state, ctrl, actions=None, *, check_fn=None):
        if check_fn is not None:
            check_fn(actions)
        m = self.mj_model
        batch_shape = np.shape(state)[:-1]
        nbatch = int(np.prod(batch_shape))
        state = np.asarray(state, np.float64).reshape(nbatch, self._nstate)
        control = np.repeat(np.reshape(np.asarray(ctrl, np.float64), (nbatch, 1, m.nu)), self.n_substeps, axis=1)
        cold = np.zeros((nbatch, m.nv))
        chunk = rollout_chunk(nbatch, self.nthread)
        with self._lock:
            if self._quiet is not None:
                before, _ = self._rollout.rollout(
                    self._quiet, self._datas, state, control[:, :-1], initial_warmstart=cold, chunk_size=chunk
                )
                state, control = before[:, -1], control[:, -1:]
            out_state, out_sens = self._rollout.rollout(
                m, self._datas, state, control, initial_warmstart=cold, chunk_size=chunk
            )
        out = np.concatenate([out_state[:, -1], out_sens[:, -1]], axis=1).astype(np.float32)
        return out.reshape(batch_shape + out.shape[-1:])

    def _host_forward(self, state):
        # One rolled-out step records the sensors of its starting state (they
        # are computed before integration); the state itself is kept as given.
        m = self.mj_model
        batch_shape = np.shape(state)[:-1]
        nbatch = int(np.prod(batch_shape))
        state = np.asarray(state, np.float64).reshape(nbatch, self._nstate)
        with self._lock:
            _, sens = self._rollout.rollout(
                m,
                self._datas,
                state,
                np.zeros((nbatch, 1, m.nu)),
                initial_warmstart=np.zeros((nbatch, m.nv)),
                chunk_size=rollout_chunk(nbatch, self.nthread),
            )
        out = np.concatenate([state, sens[:, 0]], axis=1).astype(np.float32)
        return out.reshape(batch_shape + out.shape[-1:])

    def forward(self, physics: Physics) -> Physics:
        out = jax.pure_callback(self._host_forward, self._out_shape(), self._pack(physics), vmap_method="broadcast_all")
        return self._unpack(out)

    def step(self, physics: Physics, ctrl: jax.Array, check: Check | None = None) -> Physics:
        args = (self._pack(physics), ctrl.astype(jnp.float32))
        host = self._host_step
        if check is not None:
            # The check rides in the physics callback: one host round trip per
            # step instead of two (0.27 ms of a 6.4 ms batch-64 navigation-6 step).
            host = functools.partial(self._host_step, check_fn=check[0])
            args += (check[1],)
        out = jax.pure_callback(host, self._out_shape(), *args, vmap_method="broadcast_all")
        return self._unpack(out)


BACKENDS = {"mjx": MjxBackend, "native": NativeBackend}


def make_backend(name: str, mj_model: mujoco.MjModel, n_substeps: int) -> Backend:
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {sorted(BACKENDS)}, got {name!r}")
    return BACKENDS[name](mj_model, n_substeps)
