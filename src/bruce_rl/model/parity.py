"""MJX vs MuJoCo C: roll one model out in both engines under the same controls and compare.

:func:`mjx_vs_mujoco` starts both engines from a keyframe, drives them with the same control
sequence (the keyframe's ctrl plus a seeded Gaussian perturbation, held for 10 steps at a time and
clipped to the control ranges) and records, for every state ``s_0 .. s_N`` of the rollout, the
joint positions, the actuator lengths and the equality-constraint residuals (``efc_pos`` of the
equality rows, computed by each engine at that state).

Differences to expect: MJX leaves out the ``J̇ v`` term of connect constraints' reference
acceleration, and runs in float32 unless JAX's x64 mode is on, so the two rollouts drift apart
slowly. A standing humanoid with contacts is also a mildly chaotic system, so the gap is reported
at 0.1 s and 0.5 s as well as at the end.

Run ``python -m bruce_rl.model.parity [--mechanisms all] [--seconds 1]`` to print the report as JSON.
"""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np

#: Controls are resampled every this many steps.
CTRL_HOLD_STEPS = 10
#: Times (s) at which the gap is also reported, besides the end of the rollout.
CHECKPOINTS_S = (0.1, 0.5)


# ---------------------------------------------------------------------- model layout helpers
def control_sequence(model: mujoco.MjModel, nstep: int, key: int = 0, ctrl_noise: float = 0.05,
                     seed: int = 0, hold: int = CTRL_HOLD_STEPS) -> np.ndarray:
    """(nstep, nu) controls: keyframe ctrl + N(0, ctrl_noise) resampled every ``hold`` steps, clipped."""
    rng = np.random.default_rng(seed)
    nblock = -(-nstep // hold)
    noise = rng.normal(0.0, ctrl_noise, size=(nblock, model.nu))
    ctrl = model.key_ctrl[key][None, :] + np.repeat(noise, hold, axis=0)[:nstep]
    limited = model.actuator_ctrllimited.astype(bool)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    ctrl[:, limited] = np.clip(ctrl[:, limited], lo[limited], hi[limited])
    return ctrl


def _quaternion_qpos(model: mujoco.MjModel) -> np.ndarray:
    """qpos addresses that hold quaternions (free and ball joints)."""
    idx: list[int] = []
    for j in range(model.njnt):
        adr = int(model.jnt_qposadr[j])
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            idx += range(adr + 3, adr + 7)
        elif model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
            idx += range(adr, adr + 4)
    return np.array(idx, dtype=int)


def _base_qposadr(model: mujoco.MjModel) -> int | None:
    """qpos address of the first free joint (the floating base), or None for a fixed base."""
    for j in range(model.njnt):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            return int(model.jnt_qposadr[j])
    return None


def _mjx_equality_rows(model: mujoco.MjModel) -> np.ndarray:
    """Equality id of each of MJX's equality rows, in MJX's order (mjx/_src/constraint.py).

    MJX groups the rows by type: all connects (3 rows each), welds (6), joint couplings (1), then
    tendon couplings (1), each group in equality-id order; MuJoCo C orders them by equality id.
    """
    rows: list[int] = []
    for eq_type, nrow in ((mujoco.mjtEq.mjEQ_CONNECT, 3), (mujoco.mjtEq.mjEQ_WELD, 6),
                          (mujoco.mjtEq.mjEQ_JOINT, 1), (mujoco.mjtEq.mjEQ_TENDON, 1)):
        for i in np.nonzero(model.eq_type == eq_type)[0]:
            rows += [int(i)] * nrow
    if model.opt.disableflags & (mujoco.mjtDisableBit.mjDSBL_EQUALITY | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT):
        rows = []
    return np.array(rows, dtype=int)


def _per_equality_norm(pos: np.ndarray, eq_of_row: np.ndarray, neq: int) -> np.ndarray:
    """(T, nrow) residual rows -> (T, neq) Euclidean norm of each equality's rows."""
    out = np.zeros((pos.shape[0], neq))
    for i in range(neq):
        sel = eq_of_row == i
        if sel.any():
            out[:, i] = np.linalg.norm(pos[:, sel], axis=1)
    return out


def _quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between unit quaternions, rowwise."""
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    q2 = q2 / np.linalg.norm(q2, axis=-1, keepdims=True)
    dot = np.clip(np.abs(np.sum(q1 * q2, axis=-1)), 0.0, 1.0)
    return 2.0 * np.arccos(dot)


def _violation_summary(per_eq: np.ndarray, eq_norm: np.ndarray, model: mujoco.MjModel) -> dict:
    """Max equality violation over the rollout: all rows together, and per constraint type."""
    out: dict = {"efc_pos_norm_max": float(np.max(eq_norm)) if eq_norm.size else 0.0}
    names = {mujoco.mjtEq.mjEQ_CONNECT: ("connect", "_m"), mujoco.mjtEq.mjEQ_WELD: ("weld", ""),
             mujoco.mjtEq.mjEQ_JOINT: ("joint", ""), mujoco.mjtEq.mjEQ_TENDON: ("tendon", "")}
    for eq_type, (name, unit) in names.items():
        sel = model.eq_type == eq_type
        if sel.any():
            worst_per_eq = np.max(per_eq[:, sel], axis=0)
            worst = int(np.nonzero(sel)[0][np.argmax(worst_per_eq)])
            out[f"{name}_max{unit}"] = float(np.max(worst_per_eq))
            out[f"{name}_worst"] = model.equality(worst).name or str(worst)
            out[f"{name}_worst_time_s"] = float(np.argmax(per_eq[:, worst]) * model.opt.timestep)
    return out


# ---------------------------------------------------------------------- the two engines
def _rollout_c(model: mujoco.MjModel, key: int, ctrl: np.ndarray) -> dict:
    """MuJoCo C: states 0..N with actuator lengths and equality residuals at each."""
    nstep = ctrl.shape[0]
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, key)
    qpos = np.empty((nstep + 1, model.nq))
    act = np.empty((nstep + 1, model.nu))
    per_eq = np.zeros((nstep + 1, model.neq))
    eq_norm = np.zeros(nstep + 1)
    qpos[0] = data.qpos

    def record(k: int) -> None:
        act[k] = data.actuator_length
        rows = np.nonzero(data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)[0]
        pos, ids = data.efc_pos[rows], data.efc_id[rows]
        eq_norm[k] = np.linalg.norm(pos)
        np.add.at(per_eq[k], ids, pos**2)

    start = time.perf_counter()
    for k in range(nstep):
        data.ctrl[:] = ctrl[k]
        mujoco.mj_step(model, data)  # derived fields (actuator_length, efc_*) are those of state k
        record(k)
        qpos[k + 1] = data.qpos
    mujoco.mj_forward(model, data)  # derived fields of the final state
    record(nstep)
    wall = time.perf_counter() - start
    return {"qpos": qpos, "actuator_length": act, "per_eq": np.sqrt(per_eq), "eq_norm": eq_norm, "wall_s": wall,
            "finite": bool(np.all(np.isfinite(qpos)))}


def _rollout_mjx(model: mujoco.MjModel, key: int, ctrl: np.ndarray) -> dict:
    """MJX (JAX backend): jit(lax.scan(mjx.step)); same records as :func:`_rollout_c`."""
    import jax
    import jax.numpy as jp

    import bruce_rl.engines.base  # noqa: F401  (imports mjx without its "Failed to import warp" notes)
    from mujoco import mjx

    try:
        mx = mjx.put_model(model)
        dx = mjx.make_data(mx)
    except NotImplementedError as exc:
        raise NotImplementedError(f"MJX cannot load this model: {exc}") from exc
    ftype = dx.qpos.dtype
    dx = dx.replace(qpos=jp.asarray(model.key_qpos[key], ftype), qvel=jp.asarray(model.key_qvel[key], ftype),
                    act=jp.asarray(model.key_act[key], ftype), ctrl=jp.asarray(model.key_ctrl[key], ftype),
                    time=jp.asarray(model.key_time[key], ftype),
                    mocap_pos=jp.asarray(model.key_mpos[key].reshape(-1, 3), ftype),
                    mocap_quat=jp.asarray(model.key_mquat[key].reshape(-1, 4), ftype))
    eq_rows = _mjx_equality_rows(model)
    ne = int(eq_rows.size)

    def rollout(mx, dx, ctrl):
        def body(d, c):
            new = mjx.step(mx, d.replace(ctrl=c))  # derived fields are those of the pre-step state
            # Keep the carry's dtypes (under x64, make_data's int32 index fields come back int64).
            new = jax.tree_util.tree_map(lambda a, b: a.astype(b.dtype), new, d)
            return new, (new.qpos, new.actuator_length, new._impl.efc_pos[:ne])

        d, (qpos, act, efc) = jax.lax.scan(body, dx, ctrl)
        d = mjx.forward(mx, d)
        act = jp.concatenate([act, d.actuator_length[None]])
        efc = jp.concatenate([efc, d._impl.efc_pos[:ne][None]])
        return qpos, act, efc

    ctrl_j = jp.asarray(ctrl, ftype)
    start = time.perf_counter()
    try:
        compiled = jax.jit(rollout).lower(mx, dx, ctrl_j).compile()
    except NotImplementedError as exc:
        raise NotImplementedError(f"MJX cannot step this model: {exc}") from exc
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    qpos, act, efc = jax.block_until_ready(compiled(mx, dx, ctrl_j))
    wall = time.perf_counter() - start
    qpos = np.concatenate([np.asarray(model.key_qpos[key])[None], np.asarray(qpos, dtype=float)])
    act, efc = np.asarray(act, dtype=float), np.asarray(efc, dtype=float)
    if dx._impl.ne != ne:
        raise RuntimeError(f"MJX has {dx._impl.ne} equality rows, expected {ne} from the model's equalities")
    per_eq = _per_equality_norm(efc, eq_rows, model.neq)
    return {"qpos": qpos, "actuator_length": act, "per_eq": per_eq,
            "eq_norm": np.linalg.norm(efc, axis=1) if ne else np.zeros(len(act)),
            "wall_s": wall, "compile_s": compile_s, "dtype": str(ftype),
            "finite": bool(np.all(np.isfinite(qpos)) and np.all(np.isfinite(act)) and np.all(np.isfinite(efc)))}


# ---------------------------------------------------------------------- comparison
def _gaps(model: mujoco.MjModel, a: dict, b: dict) -> dict[str, np.ndarray]:
    """Per-state gaps between two rollouts."""
    quat = _quaternion_qpos(model)
    keep = np.setdiff1d(np.arange(model.nq), quat)
    gaps = {"qpos": np.max(np.abs(a["qpos"][:, keep] - b["qpos"][:, keep]), axis=1),
            "actuator_length": np.max(np.abs(a["actuator_length"] - b["actuator_length"]), axis=1)
            if model.nu else np.zeros(len(a["qpos"]))}
    base = _base_qposadr(model)
    if base is not None:
        gaps["base_pos"] = np.linalg.norm(a["qpos"][:, base:base + 3] - b["qpos"][:, base:base + 3], axis=1)
        gaps["base_ang"] = _quat_angle(a["qpos"][:, base + 3:base + 7], b["qpos"][:, base + 3:base + 7])
    return gaps


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


#: The gaps reported (name, unit suffix of their keys).
_GAPS = (("qpos", ""), ("base_pos", "_m"), ("base_ang", "_rad"), ("actuator_length", ""))


def _travel(model: mujoco.MjModel, qpos: np.ndarray) -> dict:
    """How far a rollout moved from its start: a gap means something only against motion well beyond it."""
    keep = np.setdiff1d(np.arange(model.nq), _quaternion_qpos(model))
    base = _base_qposadr(model)
    return {"qpos_travel_max": _finite_or_none(np.max(np.abs(qpos[:, keep] - qpos[:1, keep]))),
            "base_travel_max_m": None if base is None else _finite_or_none(
                np.max(np.linalg.norm(qpos[:, base:base + 3] - qpos[:1, base:base + 3], axis=1)))}


def _gaps_at_checkpoints(gaps: dict[str, np.ndarray], nstep: int, dt: float) -> dict:
    """The gaps at ``CHECKPOINTS_S`` inside the rollout and at its end, with the maxima so far."""
    at: dict = {}
    for t in sorted({*(t for t in CHECKPOINTS_S if t < nstep * dt - 0.5 * dt), nstep * dt}):
        k = min(nstep, int(round(t / dt)))
        at[f"{t:g}"] = {f"{name}_diff{unit}": _finite_or_none(gaps[name][k]) for name, unit in _GAPS if name in gaps}
        at[f"{t:g}"].update({f"{name}_max_diff_so_far{unit}": _finite_or_none(np.max(gaps[name][:k + 1]))
                             for name, unit in (("qpos", ""), ("base_pos", "_m")) if name in gaps})
    return at


def mjx_vs_mujoco(model: mujoco.MjModel, seconds: float = 1.0, key: int = 0, ctrl_noise: float = 0.05,
                  seed: int = 0, x64: bool = False) -> dict:
    """Roll ``model`` out from keyframe ``key`` for ``seconds`` in MuJoCo C and in MJX; compare.

    Both engines get the same controls (:func:`control_sequence`). Gaps are maxima over the
    non-quaternion qpos (rad or m), the Euclidean base-position distance (m) and the base rotation
    angle (rad), and the max over actuators of ``actuator_length``; ``*_max`` is the maximum over
    the whole rollout, ``*_final`` the value at its end, ``at_s`` the values at 0.1 s, 0.5 s and
    the end; ``qpos_travel_max`` and ``base_travel_max_m`` how far MuJoCo C's rollout moved from
    its start (the scale the gaps are judged against). Equality violation per engine: ``efc_pos_norm_max`` is the max over states of the
    Euclidean norm of all equality rows of ``efc_pos`` (mixed units: connects in m, tendon
    couplings in rad), ``connect_max_m`` / ``tendon_max`` the worst single constraint of each type.
    ``x64=True`` runs MJX in float64 (``jax.enable_x64``), separating precision from the model
    differences between the engines. The result is JSON-serialisable.
    """
    import jax

    dt = float(model.opt.timestep)
    nstep = max(1, int(round(seconds / dt)))
    ctrl = control_sequence(model, nstep, key, ctrl_noise, seed)
    c = _rollout_c(model, key, ctrl)
    with jax.enable_x64(x64):
        x = _rollout_mjx(model, key, ctrl)
    gaps = _gaps(model, c, x)

    report: dict = {
        "model": model.names.split(b"\0", 1)[0].decode() if isinstance(model.names, bytes) else "",
        "seconds": nstep * dt, "timestep": dt, "nstep": nstep, "key": key, "ctrl_noise": ctrl_noise, "seed": seed,
        "ctrl_hold_steps": CTRL_HOLD_STEPS, "mjx_dtype": x["dtype"], "mjx_finite": x["finite"],
        "c_finite": c["finite"],
    }
    for name, unit in _GAPS:
        if name not in gaps:
            report[f"{name}_max_diff{unit}"] = report[f"{name}_final_diff{unit}"] = None
            continue
        g = gaps[name]
        report[f"{name}_max_diff{unit}"] = _finite_or_none(np.max(g))
        report[f"{name}_final_diff{unit}"] = _finite_or_none(g[-1])
    report["qpos_note"] = "qpos gaps exclude quaternion coordinates"
    report.update(_travel(model, c["qpos"]))
    report["at_s"] = _gaps_at_checkpoints(gaps, nstep, dt)
    report["eq_violation_c"] = _violation_summary(c["per_eq"], c["eq_norm"], model)
    report["eq_violation_mjx"] = _violation_summary(x["per_eq"], x["eq_norm"], model)
    for side in ("eq_violation_c", "eq_violation_mjx"):
        report[side] = {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in report[side].items()}
    report["mjx_compile_s"] = x["compile_s"]
    report["mjx_wall_s"] = x["wall_s"]
    report["c_wall_s"] = c["wall_s"]
    return report
