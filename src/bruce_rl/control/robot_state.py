"""The closed-chain model seen in output (serial) coordinates, from MuJoCo itself.

BRUCE's closed-chain model has 34 dofs: the floating base (6), per leg the hip yaw and the four
output joints (hip pitch, hip roll, knee, ankle) plus six dofs that the mechanisms determine
(two differential rotors, the ankle crank, the ankle motor rotor, two coupler joints), and the
arms (6). The equality constraints (tendon couplings of eq. 1, point constraints of eqs. 4 and 7)
leave 22 independent coordinates: base, the 10 leg outputs, the 6 arm joints. The whole-body
controller works in those coordinates ("output space"), exactly like a serial robot, but with
the closed chains' mass, rotor inertia and transmission included:

* ``G = dq_full/dq_red`` spans the null space of the equality-constraint Jacobian
  (``J_eq G = 0``), computed from ``data.efc_J`` at every control step;
* reduced dynamics ``M_r = G^T M G``, ``h_r = G^T (qfrc_bias - qfrc_passive + M Gdot q_red)``
  from ``mj_fullM`` / ``qfrc_bias`` (constraint forces drop out because ``G^T J_eq^T = 0``);
* task Jacobians ``J_r = J G`` from ``mj_jacSite`` / ``mj_jacBody`` / ``mj_jacSubtreeCom``.

The motor torques that realise an output torque follow from virtual work through the
mechanisms, ``u = J_m^T tau_out`` with ``J_m = dq_out/dq_motor``; :mod:`torque_map` computes
``J_m`` from the mechanism library, and :func:`motor_jacobian_mujoco` from MuJoCo's actuator
moment arms and ``G`` (an independent check of the library, used at reset and in the tests).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

SIDES = ("r", "l")
#: Output joints of one leg in the order the controller uses (hip yaw/roll/pitch, knee, ankle).
LEG_OUTPUTS = ("hip_yaw", "hip_roll", "hip_pitch", "knee_pitch", "ankle_pitch")
LEG_MOTORS = ("hip_yaw", "hip_motor1", "hip_motor2", "knee_motor", "ankle_motor")
ARM_JOINTS = ("shoulder_pitch", "shoulder_roll", "elbow_pitch")


def _joint(model: mujoco.MjModel, name: str) -> int:
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if jid < 0:
        raise KeyError(f"joint {name!r} not found in the model: the controller needs BRUCE built by "
                       f"bruce_rl.model.build (joint names as in src/bruce_rl/model/builder.py)")
    return jid


def _id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    oid = mujoco.mj_name2id(model, obj, name)
    if oid < 0:
        raise KeyError(f"{obj.name[6:].lower()} {name!r} not found in the model: build BRUCE with "
                       f"bruce_rl.model.build")
    return oid


@dataclasses.dataclass(frozen=True)
class RobotIndex:
    """Names -> indices, resolved once per model (never by hard-coded index)."""

    nv: int
    red_dofs: np.ndarray          # full dof index of each reduced coordinate (22)
    dep_dofs: np.ndarray          # dofs fixed by the mechanisms' constraints
    act_red: np.ndarray           # reduced indices of the 16 actuated outputs (legs r, l, arms r, l)
    actuators: np.ndarray         # actuator ids in the order of act_red's motors (ACTUATORS order)
    leg_red: dict                 # side -> reduced indices of LEG_OUTPUTS
    arm_red: dict                 # side -> reduced indices of ARM_JOINTS
    qposadr: dict                 # joint name -> qpos address
    base_body: int
    foot_body: dict               # side -> ankle (foot) body id
    foot_site: dict
    toe_site: dict
    heel_site: dict
    touch_sensor: dict            # side -> sensor adr of foot_touch

    @property
    def n_red(self) -> int:
        return len(self.red_dofs)

    @staticmethod
    def from_model(model: mujoco.MjModel) -> "RobotIndex":
        free = _joint(model, "floating_base")
        if model.jnt_type[free] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError("floating_base must be a free joint: build with BuildOptions(fixed_base=False)")
        f0 = model.jnt_dofadr[free]
        red = list(range(f0, f0 + 6))
        leg_red, arm_red = {}, {}
        for s in SIDES:
            leg_red[s] = np.arange(len(red), len(red) + 5)
            red += [model.jnt_dofadr[_joint(model, f"{j}_{s}")] for j in LEG_OUTPUTS]
        for s in SIDES:
            arm_red[s] = np.arange(len(red), len(red) + 3)
            red += [model.jnt_dofadr[_joint(model, f"{j}_{s}")] for j in ARM_JOINTS]
        red_arr = np.array(red)
        dep = np.array([d for d in range(model.nv) if d not in set(red)], dtype=int)
        act_red = np.concatenate([leg_red["r"], leg_red["l"], arm_red["r"], arm_red["l"]])
        names = [f"{m}_{s}" for s in SIDES for m in LEG_MOTORS] + [f"{m}_{s}" for s in SIDES for m in ARM_JOINTS]
        actuators = np.array([_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names])
        qposadr = {model.joint(j).name: int(model.jnt_qposadr[j]) for j in range(model.njnt)}
        O = mujoco.mjtObj
        return RobotIndex(
            nv=model.nv, red_dofs=red_arr, dep_dofs=dep, act_red=act_red, actuators=actuators,
            leg_red=leg_red, arm_red=arm_red, qposadr=qposadr,
            base_body=_id(model, O.mjOBJ_BODY, "base_link"),
            foot_body={s: _id(model, O.mjOBJ_BODY, f"ankle_pitch_{s}") for s in SIDES},
            foot_site={s: _id(model, O.mjOBJ_SITE, f"foot_{s}") for s in SIDES},
            toe_site={s: _id(model, O.mjOBJ_SITE, f"toe_{s}") for s in SIDES},
            heel_site={s: _id(model, O.mjOBJ_SITE, f"heel_{s}") for s in SIDES},
            touch_sensor={s: int(model.sensor_adr[_id(model, O.mjOBJ_SENSOR, f"foot_touch_{s}")]) for s in SIDES})


#: Rows of the stacked task Jacobian (``reduced_state``): CoM, base rotation, the contact points
#: (toe, heel of each foot, in the order of the WBC's force vector), then per foot the sole site's
#: translation and the foot's rotation. One stack makes ``J G`` and ``J G qd`` one product each.
ROW_COM, ROW_BASE_ROT, ROW_CONTACT = slice(0, 3), slice(3, 6), slice(6, 18)
N_TASK_ROWS = 30


def _foot_rows(k: int) -> slice:
    """Rows of foot ``k`` (SIDES order) in the task stack: sole translation (3), then foot rotation (3)."""
    return slice(18 + 6 * k, 24 + 6 * k)


class Workspace:
    """Scratch buffers of :func:`reduced_state`, made once per model: the hot path then allocates
    only the arrays it returns (the controller keeps those across ticks, so they are never reused)."""

    def __init__(self, model: mujoco.MjModel, idx: "RobotIndex"):
        nv, nr = model.nv, idx.n_red
        self.M_full = np.zeros((nv, nv))
        self.J = np.zeros((N_TASK_ROWS, nv))
        # G's fixed part: the identity on the reduced coordinates
        self.G0 = np.zeros((nv, nr))
        self.G0[idx.red_dofs, np.arange(nr)] = 1.0
        self.moment = np.zeros((model.nu, nv))
        # the sites whose positions the controller reads: the contact points, then the soles
        self.sites = np.array([idx.toe_site[s] if p == "toe" else idx.heel_site[s] for s in SIDES
                               for p in ("toe", "heel")] + [idx.foot_site[s] for s in SIDES])
        self.feet = np.array([idx.foot_body[s] for s in SIDES])
        self.touch = np.array([idx.touch_sensor[s] for s in SIDES])
        # views of the stack, one per mj_jac* call
        J = self.J
        self.jac_calls = [(mujoco.mj_jacSite, J[6 + 3 * k:9 + 3 * k], None, int(site))
                          for k, site in enumerate(self.sites[:4])]
        for k, s in enumerate(SIDES):
            r = _foot_rows(k).start
            self.jac_calls += [(mujoco.mj_jacSite, J[r:r + 3], None, idx.foot_site[s]),
                               (mujoco.mj_jacBody, None, J[r + 3:r + 6], idx.foot_body[s])]


def constraint_basis(model: mujoco.MjModel, data: mujoco.MjData, idx: RobotIndex,
                     G0: np.ndarray | None = None) -> np.ndarray:
    """``G = dq_full/dq_red`` (nv x n_red) from the equality rows of ``data.efc_J`` (after
    mj_fwdPosition); ``G0``: its fixed identity part (``Workspace.G0``), else made here.

    Dependent velocities solve ``J_eq[:, dep] qd_dep = -J_eq[:, red] qd_red``. A planar point
    constraint contributes a zero out-of-plane row, so the system is solved in the least-squares
    sense; it is consistent (rank = number of dependent dofs), which the check below enforces.
    """
    if G0 is None:
        G0 = np.zeros((idx.nv, idx.n_red))
        G0[idx.red_dofs, np.arange(idx.n_red)] = 1.0
    G = G0.copy()
    if len(idx.dep_dofs) == 0:
        return G
    if data.ne == 0:
        raise RuntimeError("no equality constraint rows in data.efc_J: call mujoco.mj_forward first, and "
                           "do not disable equality constraints (opt.disableflags)")
    J = equality_jacobian(model, data)
    Jd, Jr = J[:, idx.dep_dofs], J[:, idx.red_dofs]
    # least squares by the normal equations (a 12 x 12 solve: a third of lstsq's SVD at 500 Hz);
    # a chain that fixes fewer dofs than it should makes them singular (or the ratios unbounded)
    JdT = Jd.T
    try:
        sol = np.linalg.solve(JdT @ Jd, -JdT @ Jr)
    except np.linalg.LinAlgError:
        sol = None
    if sol is None or not np.abs(sol).max() < 1e6:
        rank = np.linalg.matrix_rank(Jd)
        raise RuntimeError(f"the mechanisms' constraints fix only {rank} of {len(idx.dep_dofs)} dependent dofs: "
                           f"the chain is singular here or a mechanism is open; use the all-closed model")
    G[idx.dep_dofs] = sol
    return G


def equality_jacobian(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The equality constraints' rows of ``data.efc_J`` (``data.ne`` x nv): MuJoCo puts them first."""
    if mujoco.mj_isSparse(model):
        return efc_dense(model, data)[:data.ne]
    return data.efc_J[:data.ne * model.nv].reshape(data.ne, model.nv)


def efc_dense(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """``data.efc_J`` as a dense ``nefc x nv`` array (MuJoCo stores it sparse or dense)."""
    if mujoco.mj_isSparse(model):
        out = np.zeros((data.nefc, model.nv))
        mujoco.mju_sparse2dense(out, data.efc_J, data.efc_J_rownnz, data.efc_J_rowadr, data.efc_J_colind)
        return out
    return data.efc_J[:data.nefc * model.nv].reshape(data.nefc, model.nv)


def motor_jacobian_mujoco(model: mujoco.MjModel, data: mujoco.MjData, idx: RobotIndex, G: np.ndarray,
                          moment: np.ndarray | None = None) -> np.ndarray:
    """``D = dq_motor/dq_out`` (16 x 16, actuators x actuated outputs) from the actuator moment arms;
    ``moment``: an (nu x nv) buffer for them (``Workspace.moment``), else made here.

    The generalized force of the actuators on the reduced coordinates is ``G^T moment^T u``; its
    actuated part is ``D^T u``, hence ``u = D^{-T} tau_out = J_m^T tau_out`` with ``J_m = D^{-1}``.
    """
    if moment is None:
        moment = np.zeros((model.nu, model.nv))
    mujoco.mju_sparse2dense(moment, data.actuator_moment, data.moment_rownnz, data.moment_rowadr, data.moment_colind)
    return moment[idx.actuators] @ G[:, idx.act_red]


@dataclasses.dataclass
class ReducedState:
    """Everything the controllers need at one instant, in reduced (output) coordinates."""

    G: np.ndarray
    M: np.ndarray          # n_red x n_red
    h: np.ndarray          # n_red
    qd: np.ndarray         # reduced velocities
    com: np.ndarray
    com_vel: np.ndarray
    J_com: np.ndarray      # 3 x n_red
    R_base: np.ndarray
    w_base: np.ndarray     # world angular velocity of the base
    J_base_rot: np.ndarray
    foot_pos: dict         # side -> sole centre site position
    foot_R: dict
    J_foot: dict           # side -> (6 x n_red): [translation of the sole site; rotation of the foot]
    J_point: dict          # side -> {"toe": 3 x n_red, "heel": 3 x n_red}
    point_pos: dict
    touch: dict            # side -> touch sensor value (N)
    J_tasks: np.ndarray    # (N_TASK_ROWS x n_red) all of the above stacked, rows ROW_* / _foot_rows
    J_contact: np.ndarray  # (12 x n_red) the J_point rows stacked in the WBC's force order (wbc.force_slice)
    contact_pos: np.ndarray  # (4 x 3) the contact points' positions, same order
    contact_vel: np.ndarray  # (12,) J_contact qd
    foot_vel: dict         # side -> (6,) J_foot qd


def reduced_state(model: mujoco.MjModel, data: mujoco.MjData, idx: RobotIndex,
                  G_prev: np.ndarray | None = None, ws: Workspace | None = None) -> ReducedState:
    """Reduced dynamics and task Jacobians at ``data``: it needs MuJoCo's position and velocity
    stages (``mj_fwdPosition`` + ``mj_fwdVelocity``, or ``mj_forward``), and the acceleration stage
    for the touch sensors. ``ws``: the model's buffers (``Workspace``), else made here."""
    if ws is None:
        ws = Workspace(model, idx)
    G = constraint_basis(model, data, idx, ws.G0)
    qd = data.qvel[idx.red_dofs]
    M_full = ws.M_full
    mujoco.mj_fullM(model, data, M_full)
    bias = data.qfrc_bias - data.qfrc_passive
    if G_prev is not None:  # G changes with the configuration: Gdot qd by a backward difference
        bias += M_full @ ((G - G_prev) / model.opt.timestep @ qd)
    M = G.T @ M_full @ G
    h = G.T @ bias
    # every task Jacobian into one stack, then through G and qd at once
    J = ws.J
    mujoco.mj_jacSubtreeCom(model, data, J[ROW_COM], idx.base_body)
    mujoco.mj_jacBody(model, data, None, J[ROW_BASE_ROT], idx.base_body)
    for fn, jp, jr, obj in ws.jac_calls:
        fn(model, data, jp, jr, obj)
    JG = J @ G
    v = JG @ qd
    pos = data.site_xpos[ws.sites]
    feet_R = data.xmat[ws.feet].reshape(len(SIDES), 3, 3)
    touch = data.sensordata[ws.touch]
    J_point, point_pos, J_foot, foot_vel = {}, {}, {}, {}
    for k, s in enumerate(SIDES):
        r = 6 + 6 * k
        J_point[s] = {"toe": JG[r:r + 3], "heel": JG[r + 3:r + 6]}
        point_pos[s] = {"toe": pos[2 * k], "heel": pos[2 * k + 1]}
        J_foot[s], foot_vel[s] = JG[_foot_rows(k)], v[_foot_rows(k)]
    return ReducedState(G=G, M=M, h=h, qd=qd, com=data.subtree_com[idx.base_body].copy(), com_vel=v[ROW_COM],
                        J_com=JG[ROW_COM], R_base=data.xmat[idx.base_body].reshape(3, 3).copy(),
                        w_base=v[ROW_BASE_ROT], J_base_rot=JG[ROW_BASE_ROT],
                        foot_pos={s: pos[4 + k] for k, s in enumerate(SIDES)},
                        foot_R={s: feet_R[k] for k, s in enumerate(SIDES)}, J_foot=J_foot, J_point=J_point,
                        point_pos=point_pos, touch={s: float(touch[k]) for k, s in enumerate(SIDES)},
                        J_tasks=JG, J_contact=JG[ROW_CONTACT], contact_pos=pos[:4], contact_vel=v[ROW_CONTACT], foot_vel=foot_vel)
