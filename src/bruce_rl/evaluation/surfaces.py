"""Contact parameter sets standing for the paper's three test surfaces (§V-C-3, Table "In-place
stepping success": synthetic grass, foam, smooth concrete).

The paper gives no contact parameters, so every value here is ASSUMED, chosen from what each
surface does to a small rubber-soled foot, in MuJoCo's terms:

* ``friction`` = (sliding, torsional, rolling). MuJoCo combines two geoms' frictions with max()
  and mixes their solref and solimp; BRUCE's soles have sliding friction 1.0, so a floor of 0.4
  alone would change nothing. A surface therefore sets its friction, solref and solimp on the
  floor *and* the feet, so the foot-floor contact has exactly them, on every engine (MJX's geom
  priority is static, the same for all simulations of a batch).
* ``solref`` = (time constant s, damping ratio): the contact's spring-damper. A larger time
  constant is a softer floor; a damping ratio above 1 absorbs the impact (no rebound), below 1
  lets the foot bounce. MuJoCo needs the time constant >= 2 physics steps (4 ms at 2 ms).
* ``solimp`` = (d0, dwidth, width m, midpoint, power): impedance rising from d0 to dwidth over
  ``width`` of penetration. A wide width with a low d0 lets the foot sink (foam, grass pile).

The model's own floor (what training saw) is ``training``: the floor's friction (1, 0.005, 0.0001)
with the soles' (1, 0.02, 0.01) winning by max, solref (0.02, 1), solimp (0.9, 0.95, 0.001, 0.5, 2);
the model is left as built.
"""

from __future__ import annotations

import dataclasses

import mujoco


@dataclasses.dataclass(frozen=True)
class Surface:
    name: str
    friction: tuple[float, float, float]
    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float]
    rationale: str = ""

    def __post_init__(self) -> None:
        if self.solref[0] < 0.004:
            raise ValueError(f"surface {self.name}: solref time constant {self.solref[0]} s is below 2 physics "
                             f"steps (0.004 s); MuJoCo would silently stiffen it")
        if not 0 < self.friction[0]:
            raise ValueError(f"surface {self.name}: sliding friction must be > 0, got {self.friction[0]}")


#: The paper's three surfaces (ASSUMED values, see the module docstring and each rationale).
GRASS = Surface(
    "synthetic_grass", friction=(1.1, 0.05, 0.005), solref=(0.03, 1.5), solimp=(0.8, 0.95, 0.008, 0.5, 2),
    rationale="'highly resistive' (paper): high sliding friction, pile that resists twisting and rolling "
              "(10x torsional/rolling friction), softer than the floor (30 ms time constant) and overdamped "
              "(ratio 1.5: the fibres absorb the impact), 8 mm impedance width: standing, the base sits 3.8 mm lower "
              "than on the training floor")
FOAM = Surface(
    "foam", friction=(1.2, 0.03, 0.003), solref=(0.04, 1.0), solimp=(0.8, 0.95, 0.01, 0.5, 2),
    rationale="'high-friction foam' (paper): the highest friction and the softest contact (40 ms time constant, "
              "critically damped, 1 cm impedance width): standing, the base sits 4.7 mm lower than on the training "
              "floor (a gym mat under 4.8 kg); the foot lands on a yielding, tilting support. (A 60 ms, 2 cm foam "
              "swallowed the standing robot: it sank and toppled within 2 s, servos holding the pose)")
CONCRETE = Surface(
    "smooth_concrete", friction=(0.45, 0.005, 0.0001), solref=(0.006, 0.6), solimp=(0.95, 0.99, 0.0005, 0.5, 2),
    rationale="'smooth, low-friction concrete' (paper; 'slippery' in the locomotion figure): rubber on polished "
              "concrete ~0.45, a hard contact (6 ms time constant, 0.5 mm width) that is underdamped (ratio 0.6) "
              "so the foot bounces, the failure mode the paper names for hard concrete; standing sink < 0.1 mm")
TRAINING = Surface("training", friction=(1.0, 0.005, 0.0001), solref=(0.02, 1.0), solimp=(0.9, 0.95, 0.001, 0.5, 2),
                   rationale="the model's own floor, as in training (the sole's friction 1.0 wins by max)")

SURFACES = {s.name: s for s in (GRASS, FOAM, CONCRETE, TRAINING)}


def with_friction(base: Surface, mu: float) -> Surface:
    """``base`` with a different sliding friction (robustness: frictions outside what training saw)."""
    return dataclasses.replace(base, name=f"{base.name}_mu{mu:g}", friction=(mu, *base.friction[1:]))


def contact_geoms(model: mujoco.MjModel) -> list[int]:
    """The floor and the feet: the geoms a surface sets."""
    return [model.geom("floor").id, *(model.geom(f"foot_{s}").id for s in "rl")]


def apply(model: mujoco.MjModel, surface: Surface) -> None:
    """Set ``surface`` on the floor and feet of ``model`` (in place): the MPC's plain MuJoCo loop.
    The RL evaluation sets the same through the environment (``LocomotionEnv.with_floor``)."""
    if surface.name == TRAINING.name:
        return
    for g in contact_geoms(model):
        model.geom_friction[g] = surface.friction
        model.geom_solref[g] = surface.solref
        model.geom_solimp[g] = surface.solimp


def as_dict(surface: Surface) -> dict:
    d = dataclasses.asdict(surface)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}

