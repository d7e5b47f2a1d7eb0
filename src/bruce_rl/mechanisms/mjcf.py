"""MjSpec helpers shared by the mechanism builders: rotor joints, couplings, ideal transmissions."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np

from bruce_rl.mechanisms.backlash import ConstraintSoftness

#: Mass of a rotor hub or crank whose mass the published model does not give (ASSUMED). The
#: builder takes every mechanism link's mass out of the body that carries it, so all variants
#: weigh the same.
LINK_MASS_KG = 2e-3
LINK_INERTIA = (2e-7, 2e-7, 2e-7)
#: ASSUMED mass of a coupler rod (a 17-20 cm aluminium rod weighs 10-15 g). MuJoCo's constraint
#: stiffness is mass-normalised, so a realistic rod mass also keeps the point constraints stiff.
ROD_MASS_KG = 0.01


@dataclasses.dataclass(frozen=True)
class JointDynamics:
    """Passive joint/motor properties: reflected rotor inertia, viscous damping, dry friction."""

    armature: float = 0.0
    damping: float = 0.0
    frictionloss: float = 0.0


#: Passive joints of a closed chain: a little armature and damping keep the light links from
#: ringing inside a backlash deadband (numerical regularisation, not a published value).
PASSIVE_JOINT = JointDynamics(armature=1e-5, damping=1e-3, frictionloss=0.0)


def add_link_body(parent: mujoco.MjsBody, name: str, pos: Sequence[float],
                  mass: float = LINK_MASS_KG, inertia: Sequence[float] = LINK_INERTIA) -> mujoco.MjsBody:
    body = parent.add_body(name=name, pos=list(map(float, pos)))
    body.mass = mass
    body.ipos = [0.0, 0.0, 0.0]  # set explicitly, or MjSpec.to_xml() leaves the <inertial> out
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.inertia = list(inertia)
    body.explicitinertial = True
    return body


def add_rod_body(parent: mujoco.MjsBody, name: str, pos: Sequence[float], rod: Sequence[float],
                 mass: float = ROD_MASS_KG) -> mujoco.MjsBody:
    """A slender rod from the body origin along ``rod`` (body frame): COM at its middle, I = m L^2 / 12."""
    rod = np.asarray(rod, dtype=float)
    length = float(np.linalg.norm(rod))
    i_perp = mass * length**2 / 12.0
    body = parent.add_body(name=name, pos=list(map(float, pos)))
    body.mass = mass
    body.ipos = list(0.5 * rod)
    # Principal axes: along the rod (small) and across it; the rods here lie in the x-z plane.
    axis = rod / length
    body.iquat = list(_quat_x_to(axis))
    body.inertia = [max(1e-3 * i_perp, 1e-9), i_perp, i_perp]
    body.explicitinertial = True
    return body


def _quat_x_to(axis: np.ndarray) -> np.ndarray:
    """Quaternion rotating +x onto ``axis``."""
    x = np.array([1.0, 0.0, 0.0])
    c = float(np.dot(x, axis))
    if c < -1.0 + 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    v = np.cross(x, axis)
    q = np.array([1.0 + c, *v])
    return q / np.linalg.norm(q)


def add_hinge(body: mujoco.MjsBody, name: str, axis: Sequence[float], dyn: JointDynamics,
              range_rad: tuple[float, float] | None = None, ref: float = 0.0) -> mujoco.MjsJoint:
    joint = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(map(float, axis)))
    joint.armature = dyn.armature
    joint.damping = [dyn.damping, 0.0, 0.0]
    joint.frictionloss = dyn.frictionloss
    joint.ref = ref
    if range_rad is not None:
        joint.range = list(range_rad)
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    else:
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    return joint


def add_fixed_tendon(spec: mujoco.MjSpec, name: str, coefs: dict[str, float],
                     dyn: JointDynamics | None = None) -> mujoco.MjsTendon:
    tendon = spec.add_tendon(name=name)
    for joint_name, coef in coefs.items():
        tendon.wrap_joint(joint_name, float(coef))
    if dyn is not None:
        tendon.armature = dyn.armature
        tendon.damping = [dyn.damping, 0.0, 0.0]
        tendon.frictionloss = dyn.frictionloss
    return tendon


def _apply_softness(eq: mujoco.MjsEquality, softness: ConstraintSoftness) -> None:
    eq.solref = softness.solref
    eq.solimp = softness.solimp


def add_tendon_equality(spec: mujoco.MjSpec, name: str, tendon: str,
                        softness: ConstraintSoftness) -> mujoco.MjsEquality:
    """Hold a (residual) tendon at its length at qpos0: a linear coupling of joints."""
    eq = spec.add_equality(name=name, type=mujoco.mjtEq.mjEQ_TENDON, objtype=mujoco.mjtObj.mjOBJ_TENDON)
    eq.name1 = tendon
    eq.data[:5] = np.zeros(5)
    _apply_softness(eq, softness)
    return eq


def add_polynomial(spec: mujoco.MjSpec, name: str, kind: str, obj1: str, obj2: str, coefs: Sequence[float],
                   softness: ConstraintSoftness) -> mujoco.MjsEquality:
    """``y - y0 = sum_i a_i (x - x0)^i`` (paper eq. 6; MuJoCo's polycoef, i <= 4).

    ``kind = "joint"``: y, x are the joints ``obj1``, ``obj2`` (x0, y0 their qpos0);
    ``kind = "tendon"``: y, x are the lengths of fixed tendons (x0, y0 their lengths at qpos0).
    """
    if len(coefs) > 5:
        raise ValueError(f"MuJoCo's polycoef takes at most 5 coefficients (degree 4), got {len(coefs)}")
    eqtype, objtype = {"joint": (mujoco.mjtEq.mjEQ_JOINT, mujoco.mjtObj.mjOBJ_JOINT),
                       "tendon": (mujoco.mjtEq.mjEQ_TENDON, mujoco.mjtObj.mjOBJ_TENDON)}[kind]
    eq = spec.add_equality(name=name, type=eqtype, objtype=objtype)
    eq.name1 = obj1
    eq.name2 = obj2
    data = np.zeros(5)
    data[: len(coefs)] = coefs
    eq.data[:5] = data
    _apply_softness(eq, softness)
    return eq


def add_rod(spec: mujoco.MjSpec, name: str, site1: str, site2: str, length_m: float, length0_m: float,
            softness: ConstraintSoftness, width_m: float = 0.004,
            rgba: Sequence[float] = (0.9, 0.6, 0.2, 1.0)) -> mujoco.MjsEquality:
    """A massless rigid rod of ``length_m`` between two sites: a spatial tendon held at that length.

    ``length0_m`` is the sites' distance at qpos0, where MuJoCo's tendon equality is referenced
    (a loop's q = 0 need not close it exactly).

    A planar loop's coupler is a two-force member: fixing the distance between its pins closes the
    loop with one constraint row and no coupler body, where a coupler body and a point constraint
    need one dof and three rows (one of them redundant in the plane). The kinematics, singularities
    included, are the loop's; only the coupler's own inertia is lost.
    """
    tendon = spec.add_tendon(name=f"{name}_rod")
    tendon.wrap_site(site1)
    tendon.wrap_site(site2)
    tendon.width = width_m
    tendon.rgba = list(rgba)
    eq = add_tendon_equality(spec, name, f"{name}_rod", softness)
    eq.data[0] = float(length_m - length0_m)  # L - L(qpos0) = data[0]
    return eq


def add_connect(spec: mujoco.MjSpec, name: str, site1: str, site2: str,
                softness: ConstraintSoftness) -> mujoco.MjsEquality:
    """Point coincidence of two sites (paper eq. 4: p~_C = p~_D)."""
    eq = spec.add_equality(name=name, type=mujoco.mjtEq.mjEQ_CONNECT, objtype=mujoco.mjtObj.mjOBJ_SITE)
    eq.name1 = site1
    eq.name2 = site2
    _apply_softness(eq, softness)
    return eq
