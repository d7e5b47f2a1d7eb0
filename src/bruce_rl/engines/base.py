"""Engine interface and the two implementations (MuJoCo C via mujoco.batch; MJX / MuJoCo Warp)."""

from __future__ import annotations

import dataclasses
import os
import threading
from typing import Protocol

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

ENGINES = ("mujoco", "mjx", "warp")
_CLOCK_OFFSET_S = 1.0e4


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PhysicsState:
    """One simulation's state (add a leading batch axis under ``vmap``).

    ``diverged`` is set when a step went non-finite or MuJoCo C reset the simulation after an
    instability; the environment then resets that environment (and counts it).
    """

    qpos: jax.Array
    qvel: jax.Array
    act: jax.Array
    qacc_warmstart: jax.Array
    time: jax.Array
    sensordata: jax.Array
    diverged: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModelFields:
    """Per-environment model parameters (domain randomisation): replace the model's values."""

    body_mass: jax.Array       # [nbody]
    body_ipos: jax.Array       # [nbody, 3]
    body_pos: jax.Array        # [nbody, 3] (moves the terrain: geoms of static bodies ignore geom_pos)
    kp: jax.Array              # [nu] position-servo gain (gainprm[0] = kp, biasprm[1] = -kp)
    geom_pos: jax.Array        # [ngeom, 3]
    eq_solref: jax.Array       # [neq, 2] constraint stiffness (time constant, damping ratio)
    eq_solimp: jax.Array       # [neq, 5] constraint impedance: the backlash deadband

    @classmethod
    def nominal(cls, model: mujoco.MjModel) -> "ModelFields":
        f = jnp.float32
        return cls(jnp.asarray(model.body_mass, f), jnp.asarray(model.body_ipos, f), jnp.asarray(model.body_pos, f),
                   jnp.asarray(model.actuator_gainprm[:, 0], f), jnp.asarray(model.geom_pos, f),
                   jnp.asarray(model.eq_solref, f), jnp.asarray(model.eq_solimp, f))


class Engine(Protocol):
    name: str
    model: mujoco.MjModel
    substeps: int

    def init(self, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array) -> PhysicsState: ...

    def step(self, state: PhysicsState, ctrl: jax.Array, fields: ModelFields | None = None) -> PhysicsState: ...


def _sensor_shape(model: mujoco.MjModel) -> int:
    return int(model.nsensordata)


# ---------------------------------------------------------------------- MuJoCo C
class MujocoEngine:
    """MuJoCo C: ``substeps`` ``mj_step`` calls per control step on a ``mujoco.batch.Batch``.

    The batch is a scratch space: every call writes the full state in, steps, and reads it back,
    so the callback is a pure function of its inputs. One batch is kept per batch size (the
    first call with a new size creates it).

    The sensors are those ``mj_step`` leaves: of the state at the start of the control step's last
    substep (2 ms before its end), as on MJX. They are computed in that substep only: the other
    substeps run with ``mjDSBL_SENSOR`` (sensors do not act on the dynamics, so the state is
    bit-identical), which, with no ``mj_forward`` after the last substep, makes the environment's
    control step 17-19 % faster (``bruce-rl bench env``; docs/training.md, "Making it faster").
    """

    name = "mujoco"

    def __init__(self, model: mujoco.MjModel, substeps: int, nthreads: int = 0):
        self.model = model
        self.substeps = substeps
        self.nthreads = nthreads or os.cpu_count() or 1
        self._batches: dict[int, object] = {}
        self._lock = threading.Lock()

    def _batch(self, n: int):
        from mujoco import batch as mjbatch

        if n not in self._batches:
            sims = mjbatch.Batch(self.model, nsim=n, nthread=min(self.nthreads, n))
            # A field read after a step must have been bound before it: the first binding of
            # sensordata made after a step reads zeros (mujoco 4.0.1), so bind every output now.
            for name in ("qpos", "qvel", "act", "qacc_warmstart", "time", "sensordata", "ctrl"):
                sims.bind(name)
            self._batches[n] = sims
        return self._batches[n]

    def _shapes(self, lead: tuple[int, ...]):
        m = self.model
        f = jnp.float32
        return (jax.ShapeDtypeStruct(lead + (m.nq,), f), jax.ShapeDtypeStruct(lead + (m.nv,), f),
                jax.ShapeDtypeStruct(lead + (m.na,), f), jax.ShapeDtypeStruct(lead + (m.nv,), f),
                jax.ShapeDtypeStruct(lead, f), jax.ShapeDtypeStruct(lead + (_sensor_shape(m),), f),
                jax.ShapeDtypeStruct(lead, jnp.bool_))

    def _run(self, qpos, qvel, act, warm, time, ctrl, *fields, nstep: int):
        """Host side: arrays ``[B, ...]`` (or unbatched) in, the new state out."""
        qpos, qvel, act, warm, time, ctrl = (np.asarray(x, dtype=np.float64) for x in (qpos, qvel, act, warm, time, ctrl))
        fields = [np.asarray(x, dtype=np.float64) for x in fields]
        single = qpos.ndim == 1
        if single:
            qpos, qvel, act, warm, time, ctrl = (x[None] for x in (qpos, qvel, act, warm, time, ctrl))
            fields = [x[None] for x in fields]
        n = qpos.shape[0]
        bad_input = ~(np.all(np.isfinite(qpos), axis=1) & np.all(np.isfinite(qvel), axis=1))
        # MuJoCo resets a simulation that goes unstable and restarts its clock at 0: running the
        # clock from an offset makes such a reset visible as a jump back in time.
        clock = time.reshape(n) + _CLOCK_OFFSET_S
        with self._lock:
            sims = self._batch(n)
            sims.bind("qpos")[:] = qpos
            sims.bind("qvel")[:] = qvel
            if self.model.na:
                sims.bind("act")[:] = act
            sims.bind("qacc_warmstart")[:] = warm
            sims.bind("time")[:] = clock
            sims.bind("ctrl")[:] = ctrl
            if fields:
                mass, ipos, bpos, kp, gpos, solref, solimp = fields
                sims.expand("body_mass")[:] = mass
                sims.expand("body_ipos")[:] = ipos
                sims.expand("body_pos")[:] = bpos
                sims.expand("actuator_gainprm")[:, :, 0] = kp
                sims.expand("actuator_biasprm")[:, :, 1] = -kp
                sims.expand("geom_pos")[:] = gpos
                if self.model.neq:
                    sims.expand("eq_solref")[:] = solref
                    sims.expand("eq_solimp")[:] = solimp
            previous = mujoco.get_mju_user_warning()
            mujoco.set_mju_user_warning(lambda _msg: None)  # divergence is reported per env below
            try:
                if nstep:
                    flags = sims.expand("opt.disableflags")
                    if nstep > 1:
                        flags[:] = self.model.opt.disableflags | mujoco.mjtDisableBit.mjDSBL_SENSOR
                        sims.step(nstep=nstep - 1)
                    flags[:] = self.model.opt.disableflags
                    sims.step(nstep=1)
                else:
                    sims.forward()  # init: sensors of the given state
            finally:
                mujoco.set_mju_user_warning(previous)
            out = [np.array(sims.bind(k), dtype=np.float32) for k in ("qpos", "qvel", "act", "qacc_warmstart")]
            t = np.array(sims.bind("time"), dtype=np.float64).reshape(n)
            sens = np.array(sims.bind("sensordata"), dtype=np.float32)
        jumped = np.abs(t - (clock + nstep * self.model.opt.timestep)) > 0.5 * self.model.opt.timestep
        diverged = bad_input | jumped | ~np.all(np.isfinite(out[0]), axis=1)
        result = (*out, (t - _CLOCK_OFFSET_S).astype(np.float32), sens, diverged)
        if single:
            result = tuple(x[0] for x in result)
        return result

    def _call(self, qpos, qvel, act, warm, time, ctrl, nstep: int, fields: ModelFields | None = None):
        shapes = self._shapes(tuple(qpos.shape[:-1]))
        extra = () if fields is None else (fields.body_mass, fields.body_ipos, fields.body_pos, fields.kp, fields.geom_pos,
                                           fields.eq_solref, fields.eq_solimp)
        out = jax.pure_callback(lambda *a: self._run(*a, nstep=nstep), shapes, qpos, qvel, act, warm, time, ctrl,
                                *extra, vmap_method="broadcast_all")
        return PhysicsState(*out)

    def init(self, qpos, qvel, ctrl) -> PhysicsState:
        m = self.model
        lead = tuple(qpos.shape[:-1])
        zeros = jnp.zeros(lead + (m.nv,))
        return self._call(qpos, qvel, jnp.zeros(lead + (m.na,)), zeros, jnp.zeros(lead), ctrl, nstep=0)

    def step(self, state: PhysicsState, ctrl, fields: ModelFields | None = None) -> PhysicsState:
        return self._call(state.qpos, state.qvel, state.act, state.qacc_warmstart, state.time, ctrl, self.substeps,
                          fields)


# ---------------------------------------------------------------------- MJX and MuJoCo Warp
class MjxEngine:
    """MJX (``impl="jax"``) or MuJoCo Warp (``impl="warp"``), ``substeps`` steps in a ``fori_loop``."""

    def __init__(self, model: mujoco.MjModel, substeps: int, impl: str = "jax"):
        from mujoco import mjx

        self.name = "mjx" if impl == "jax" else "warp"
        self.model = model
        self.substeps = substeps
        self._mjx = mjx
        self._impl = impl
        self.mx = mjx.put_model(model, impl=impl)

    def _data(self, state: PhysicsState, ctrl):
        # Made inside the trace (zeros, not captured device arrays): captured arrays become HLO
        # constants and made one jitted step compile for over three minutes here.
        return self._mjx.make_data(self.model, impl=self._impl).replace(qpos=state.qpos, qvel=state.qvel, act=state.act, qacc_warmstart=state.qacc_warmstart,
                                time=state.time, ctrl=ctrl)

    def _state(self, d, diverged_before) -> PhysicsState:
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        return PhysicsState(d.qpos, d.qvel, d.act, d.qacc_warmstart, jnp.asarray(d.time, jnp.float32), d.sensordata,
                            jnp.logical_or(diverged_before, ~finite))

    def init(self, qpos, qvel, ctrl) -> PhysicsState:
        m = self.model
        s = PhysicsState(qpos, qvel, jnp.zeros(m.na), jnp.zeros(m.nv), jnp.zeros(()), jnp.zeros(m.nsensordata),
                         jnp.zeros((), bool))
        return self._state(self._mjx.forward(self.mx, self._data(s, ctrl)), jnp.zeros((), bool))

    def step(self, state: PhysicsState, ctrl, fields: ModelFields | None = None) -> PhysicsState:
        mx = self.mx
        if fields is not None:
            mx = mx.replace(body_mass=fields.body_mass, body_ipos=fields.body_ipos, body_pos=fields.body_pos,
                            geom_pos=fields.geom_pos,
                            eq_solref=fields.eq_solref, eq_solimp=fields.eq_solimp,
                            actuator_gainprm=mx.actuator_gainprm.at[:, 0].set(fields.kp),
                            actuator_biasprm=mx.actuator_biasprm.at[:, 1].set(-fields.kp))
        d = self._data(state, ctrl)
        # the sensors are those of the state before the last substep, as mjx.step and mj_step
        # leave them (and the MuJoCo C engine returns them)
        d = jax.lax.fori_loop(0, self.substeps, lambda _, dd: self._mjx.step(mx, dd), d)
        return self._state(d, jnp.zeros((), bool))


def make_engine(name: str, model: mujoco.MjModel, substeps: int) -> Engine:
    if name == "mujoco":
        return MujocoEngine(model, substeps)
    if name == "mjx":
        return MjxEngine(model, substeps, "jax")
    if name == "warp":
        try:
            import warp  # noqa: F401
        except ImportError:
            raise ValueError("engine 'warp' needs the warp-lang package: pip install 'bruce-rl[warp]'") from None
        return MjxEngine(model, substeps, "warp")
    raise ValueError(f"unknown engine {name!r}: choose from {', '.join(ENGINES)}")
