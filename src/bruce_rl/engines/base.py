"""Engine interface and the two implementations (MuJoCo C via mujoco.batch; MJX / MuJoCo Warp)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import io
import os
import sys
import threading
from typing import Protocol

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from bruce_rl.engines import ENGINES, ffi
from bruce_rl.files import UserError

_CLOCK_OFFSET_S = 1.0e4
#: What ``mujoco.mjx`` prints (to stdout) when the optional warp-lang is missing.
_MJX_WARP_NOTES = ("Failed to import warp", "Failed to import mujoco_warp")


def _import_mjx():
    """``(mujoco.mjx or None, what its import said about warp)``, without printing it.

    mujoco-mjx imports MuJoCo Warp when it is imported and prints "Failed to import warp: ..."
    where warp-lang is not installed, which is the normal case here (MuJoCo C and MJX need no
    warp) and reads as an error. Its words are kept for ``make_engine("warp")``'s message; any other
    output is passed on. Brax imports mjx too: a module that imports brax should import this one
    first, or mjx has already printed by the time this runs.
    """
    if "mujoco.mjx" in sys.modules:
        import mujoco.mjx as mjx
        return mjx, ""
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            import mujoco.mjx as mjx
    except ImportError:
        mjx = None
    lines = out.getvalue().splitlines()
    notes = [line for line in lines if line.startswith(_MJX_WARP_NOTES)]
    for line in lines:
        if line not in notes:
            print(line)
    return mjx, "; ".join(notes)


_mjx, _MJX_IMPORT_NOTES = _import_mjx()


def warp_available() -> tuple[bool, str]:
    """Whether MuJoCo Warp can run here, and if not why (mjx's own words where it gave them)."""
    if _mjx is None:
        return False, "mujoco-mjx is not installed"
    from mujoco.mjx import warp as mjxw

    if getattr(mjxw, "WARP_INSTALLED", False) and getattr(mjxw, "mujoco_warp", None) is not None:
        return True, ""
    # "Failed to import warp: No module named 'warp'" -> "No module named 'warp'"
    first = _MJX_IMPORT_NOTES.split("; ")[0]
    return False, first.split(": ", 1)[-1] if first else "warp-lang is not installed"


#: MuJoCo Warp's contact buffer per world. BRUCE's collision geoms made at most 7 contacts at a
#: time on the flat floor and 33 on the height field (MuJoCo C, 6 falls of 3 s under random
#: targets each; a capsule on a height field makes up to mjMAXCONPAIR = 50): 32 (the simulation
#: benchmark's number) and 128.
WARP_CONTACTS_PER_WORLD = 32
WARP_CONTACTS_PER_WORLD_HFIELD = 128


def warp_sizes(model: mujoco.MjModel, nworld: int) -> dict[str, int]:
    """``make_data(impl="warp", **warp_sizes(model, nworld))``: ``naconmax``, the contacts of all
    ``nworld`` simulations together (MuJoCo Warp pools them: its own default is sized for one world),
    and ``njmax``, the constraint rows of one world.

    The rows are an upper bound for that many contacts: every equality constraint's rows (connect 3,
    weld 6, joint and tendon 1), a row for every limited joint and tendon and every dof or tendon
    with friction loss, and each contact's rows (pyramidal cones 2 (condim - 1), elliptic condim,
    condim 1: 1) at the largest condim of the model's geoms.
    """
    if nworld < 1:
        raise ValueError(f"nworld must be >= 1, got {nworld}")
    contacts = WARP_CONTACTS_PER_WORLD_HFIELD if model.nhfield else WARP_CONTACTS_PER_WORLD
    eq_rows = {int(mujoco.mjtEq.mjEQ_CONNECT): 3, int(mujoco.mjtEq.mjEQ_WELD): 6}
    rows = sum(eq_rows.get(int(t), 1) for t in model.eq_type)
    rows += int(np.sum(model.jnt_limited)) + int(np.sum(model.tendon_limited))
    rows += int(np.sum(model.dof_frictionloss > 0)) + int(np.sum(model.tendon_frictionloss > 0))
    condim = int(model.geom_condim.max()) if model.ngeom else 1
    elliptic = model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    per_contact = 1 if condim == 1 else (condim if elliptic else 2 * (condim - 1))
    return {"naconmax": int(nworld) * contacts, "njmax": rows + per_contact * contacts}


def _per_batch(fn):
    """``fn(nworld, *args)`` of one simulation as a function of ``*args`` that knows its batch:
    under ``vmap`` it runs ``vmap(fn)`` with ``nworld`` = the batch size, alone with 1.

    MuJoCo Warp sizes its contact buffer for all the worlds of a batch at ``make_data``, which runs
    inside the vmapped step where the batch size is not visible: ``custom_vmap`` hands it over. A
    vmap nested in another sees the inner batch size only.
    """
    @jax.custom_batching.custom_vmap
    def one(*args):
        return fn(1, *args)

    @one.def_vmap
    def batched(axis_size, in_batched, *args):
        args = jax.tree_util.tree_map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))),
                                      args, tuple(in_batched))
        out = jax.vmap(functools.partial(fn, axis_size))(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return one


def usable_cores() -> list[int]:
    """The cores this process may run on: its affinity (``taskset``, a job's share of the machine),
    not the machine's count, so that ``nthreads=0`` never puts two threads on one core."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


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
    """Per-environment model parameters (domain randomisation, evaluation surfaces): replace the
    model's values. Every field but ``kp`` is the ``MjModel`` field of its name."""

    body_mass: jax.Array       # [nbody]
    body_ipos: jax.Array       # [nbody, 3]
    body_pos: jax.Array        # [nbody, 3] (moves the terrain: geoms of static bodies ignore geom_pos)
    kp: jax.Array              # [nu] position-servo gain (gainprm[0] = kp, biasprm[1] = -kp)
    geom_pos: jax.Array        # [ngeom, 3]
    geom_friction: jax.Array   # [ngeom, 3] sliding, torsional, rolling (a contact takes the max of its two geoms)
    geom_solref: jax.Array     # [ngeom, 2] contact stiffness (a contact mixes its two geoms')
    geom_solimp: jax.Array     # [ngeom, 5] contact impedance (mixed likewise)
    eq_solref: jax.Array       # [neq, 2] constraint stiffness (time constant, damping ratio)
    eq_solimp: jax.Array       # [neq, 5] constraint impedance: the backlash deadband

    @classmethod
    def nominal(cls, model: mujoco.MjModel) -> "ModelFields":
        f = jnp.float32
        return cls(**{name: jnp.asarray(_model_value(model, name), f) for name in MODEL_FIELDS})


#: ``ModelFields``' names, in order (the MuJoCo C callback passes them positionally).
MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(ModelFields))


def write_fields(model: mujoco.MjModel, fields: ModelFields) -> None:
    """``fields`` into ``model`` in place (a CPU model of the same robot), every field but ``kp``:
    the one caller, the MPC's randomised evaluation, drives torque sources, which have no gain."""
    for name in MODEL_FIELDS:
        if name != "kp":
            getattr(model, name)[:] = np.asarray(getattr(fields, name), np.float64)


def _model_value(model: mujoco.MjModel, name: str) -> np.ndarray:
    return model.actuator_gainprm[:, 0] if name == "kp" else getattr(model, name)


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
    first call with a new size creates it). The model fields of ``ModelFields`` are inputs too: a
    call without them (``init``, ``step(..., fields=None)``) runs the nominal model, whose values
    are written back into a batch that a call with fields changed.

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
        self.nthreads = nthreads or len(usable_cores())
        self._batches: dict[int, object] = {}
        self._randomized: set[int] = set()   # batch sizes whose batch holds another model's fields
        self._lock = threading.Lock()
        # the FFI target's name says what its results depend on: the model (its MJB bytes)
        mjb = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
        mujoco.mj_saveModel(model, None, mjb)
        self._target = f"bruce_rl_mujoco_{hashlib.sha256(mjb.tobytes()).hexdigest()[:20]}"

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

    def _write_fields(self, sims, n: int, fields) -> None:
        """Per-simulation model fields (``MODEL_FIELDS`` order) into the batch of size ``n``; the
        nominal model's where ``fields`` is empty (only if a call with fields changed them)."""
        m = self.model
        if fields:
            values = dict(zip(MODEL_FIELDS, fields))
            self._randomized.add(n)
        elif n in self._randomized:
            values = {name: _model_value(m, name) for name in MODEL_FIELDS}
            self._randomized.discard(n)
        else:
            return
        for name, value in values.items():
            if name == "kp":
                sims.expand("actuator_gainprm")[:, :, 0] = value
                sims.expand("actuator_biasprm")[:, :, 1] = -value
            elif getattr(m, name).size:          # no equality rows on the serial model
                sims.expand(name)[:] = value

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
            self._write_fields(sims, n, fields)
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
        extra = () if fields is None else tuple(getattr(fields, name) for name in MODEL_FIELDS)
        # an XLA FFI target rather than jax.pure_callback: JAX caches programs that call it (ffi.py)
        name = f"{self._target}_{nstep}"

        def run(args, rets):
            for ret, value in zip(rets, self._run(*args, nstep=nstep)):
                ret[...] = value

        ffi.register(name, run)
        args = tuple(jnp.asarray(x, jnp.float32) for x in (qpos, qvel, act, warm, time, ctrl, *extra))
        return PhysicsState(*ffi.call(name, shapes, *args))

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
    """MJX (``impl="jax"``) or MuJoCo Warp (``impl="warp"``), ``substeps`` steps in a ``fori_loop``.

    MuJoCo Warp's data is sized for the batch it runs in (``warp_sizes``, as ``bruce-rl bench sim``
    sizes it): under ``vmap`` the batch size reaches ``make_data`` through ``_per_batch``.
    """

    def __init__(self, model: mujoco.MjModel, substeps: int, impl: str = "jax"):
        if _mjx is None:
            raise UserError("engines 'mjx' and 'warp' need the mujoco-mjx package: pip install mujoco-mjx")
        self.name = "mjx" if impl == "jax" else "warp"
        self.model = model
        self.substeps = substeps
        self._mjx = _mjx
        self._impl = impl
        self.mx = _mjx.put_model(model, impl=impl)
        if impl == "warp":
            self._init_fn, self._step_fn = _per_batch(self._init), _per_batch(self._step)
        else:  # MJX's data does not depend on the batch
            self._init_fn, self._step_fn = functools.partial(self._init, 1), functools.partial(self._step, 1)

    def _data(self, state: PhysicsState, ctrl, nworld: int):
        # Made inside the trace (zeros, not captured device arrays): captured arrays become HLO
        # constants and made one jitted step compile for over three minutes here.
        sizes = warp_sizes(self.model, nworld) if self._impl == "warp" else {}
        return self._mjx.make_data(self.model, impl=self._impl, **sizes).replace(
            qpos=state.qpos, qvel=state.qvel, act=state.act, qacc_warmstart=state.qacc_warmstart, time=state.time,
            ctrl=ctrl)

    def _state(self, d, diverged_before) -> PhysicsState:
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        return PhysicsState(d.qpos, d.qvel, d.act, d.qacc_warmstart, jnp.asarray(d.time, jnp.float32), d.sensordata,
                            jnp.logical_or(diverged_before, ~finite))

    def init(self, qpos, qvel, ctrl) -> PhysicsState:
        return self._init_fn(qpos, qvel, ctrl)

    def step(self, state: PhysicsState, ctrl, fields: ModelFields | None = None) -> PhysicsState:
        return self._step_fn(state, ctrl, fields)

    def _init(self, nworld: int, qpos, qvel, ctrl) -> PhysicsState:
        m = self.model
        s = PhysicsState(qpos, qvel, jnp.zeros(m.na), jnp.zeros(m.nv), jnp.zeros(()), jnp.zeros(m.nsensordata),
                         jnp.zeros((), bool))
        return self._state(self._mjx.forward(self.mx, self._data(s, ctrl, nworld)), jnp.zeros((), bool))

    def _step(self, nworld: int, state: PhysicsState, ctrl, fields: ModelFields | None) -> PhysicsState:
        mx = self.mx
        if fields is not None:
            mx = mx.replace(**{name: getattr(fields, name) for name in MODEL_FIELDS if name != "kp"},
                            actuator_gainprm=mx.actuator_gainprm.at[:, 0].set(fields.kp),
                            actuator_biasprm=mx.actuator_biasprm.at[:, 1].set(-fields.kp))
        d = self._data(state, ctrl, nworld)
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
        ok, why = warp_available()
        if not ok:
            raise UserError(f"engine 'warp' needs NVIDIA Warp (warp-lang), which does not load here ({why}): "
                            f"pip install 'bruce-rl[warp]', or choose --engine mujoco or mjx")
        return MjxEngine(model, substeps, "warp")
    raise UserError(f"unknown engine {name!r}: choose from {', '.join(ENGINES)}")
