"""A stepping reference for the walk stage: motor-target offsets as a Fourier series of the gait phase.

Not in the paper. From a standing policy, PPO on the walk stage's rewards did not find stepping
on this CPU's budget (docs/training.md: the feet-phase reward stayed at what standing earns). With
``EnvConfig.gait_reference`` the motor targets become

    q_target = q_nom + scale * a_t + 1[|c| > eps] * Δq_ref(φ),
    Δq_ref(φ) = Σ_{k=1..K} A_k cos(k φ) + B_k sin(k φ),

where φ is the phase of the gait clock the policy observes (the right foot swings for φ in
[0, π), as ``rewards.phase_swing_height`` wants) and the series has no constant term, so a moving
command does not change the mean posture. The policy learns the residual that balances and steers
the step (reference + residual, as in Xie et al., "Feedback control for Cassie with deep RL",
IROS 2018).

The coefficients are fitted to the motor positions of BRUCE's own model-based controller stepping
in place on the closed-chain model (``control/reference.py``, ``bruce-rl mpc --record-reference``),
with its step time set to half the gait clock's period. The shipped fit (``data/gait_reference.json``)
replayed open loop, without a policy, keeps the nominal robot stepping for 10 s (tests/test_gait_reference.py).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from bruce_rl.files import UserError, atomic_write

DEFAULT_PATH = Path(__file__).with_name("data") / "gait_reference.json"
FORMAT = "bruce-rl gait reference 1"


def basis(phase, harmonics: int, xp=np):
    """``[cos φ, sin φ, cos 2φ, sin 2φ, ...]`` for each phase: shape ``phase.shape + (2K,)``."""
    k = xp.arange(1, harmonics + 1, dtype=xp.float32 if xp is not np else np.float64)
    angles = xp.asarray(phase)[..., None] * k
    return xp.stack([xp.cos(angles), xp.sin(angles)], axis=-1).reshape(angles.shape[:-1] + (2 * harmonics,))


def offsets(coefficients, phase, xp=np):
    """``Δq_ref(φ) = Σ_k A_k cos kφ + B_k sin kφ`` from ``coefficients`` ``[2K, n_motors]``."""
    c = xp.asarray(coefficients, dtype=xp.float32)
    return basis(phase, c.shape[0] // 2, xp) @ c


@dataclasses.dataclass(frozen=True)
class GaitReference:
    frequency_hz: float                   # the gait clock it was recorded at (one full cycle of both feet)
    coefficients: np.ndarray              # [2K, n_motors]: rows cos φ, sin φ, cos 2φ, sin 2φ, ...
    actuators: tuple[str, ...]
    source: dict = dataclasses.field(default_factory=dict)   # how it was recorded

    @property
    def harmonics(self) -> int:
        return self.coefficients.shape[0] // 2

    def offsets(self, phase, xp=np):
        """``Δq_ref(φ)`` for the motors, shape ``phase.shape + (n_motors,)``."""
        return offsets(self.coefficients, phase, xp)

    def to_json(self) -> dict:
        return {"format": FORMAT, "frequency_hz": self.frequency_hz, "harmonics": self.harmonics,
                "actuators": list(self.actuators), "coefficients": np.asarray(self.coefficients).tolist(),
                "source": self.source}

    @classmethod
    def from_json(cls, d: dict, where: str = "gait reference") -> "GaitReference":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise UserError(f"{where} is not a {FORMAT!r} file: write one with `bruce-rl mpc --record-reference FILE`")
        c = np.asarray(d["coefficients"], np.float64)
        if c.ndim != 2 or c.shape != (2 * int(d["harmonics"]), len(d["actuators"])):
            raise UserError(f"{where}: coefficients of shape {c.shape} do not match {d['harmonics']} harmonics x "
                            f"{len(d['actuators'])} actuators")
        return cls(float(d["frequency_hz"]), c, tuple(d["actuators"]), dict(d.get("source", {})))

    def save(self, path: str | Path) -> None:
        """Write ``path`` whole or not at all (a temporary file, then a rename)."""
        atomic_write(path, json.dumps(self.to_json(), indent=1))


def next_stride(stride, command, cmd_epsilon: float, control_dt_s: float, ramp_s: float, xp=np):
    """The reference's amplitude after one control step: up by ``dt / ramp`` while ``|command|`` is
    above ``cmd_epsilon``, down by as much otherwise, within [0, 1] (environment and runtime alike)."""
    rate = control_dt_s / max(ramp_s, control_dt_s)
    moving = xp.linalg.norm(xp.asarray(command)) > cmd_epsilon
    return xp.clip(stride + xp.where(moving, rate, -rate), 0.0, 1.0)


def for_clock(frequency_hz: float, actuators) -> GaitReference:
    """The shipped reference, checked against the gait clock and the motors it must drive."""
    ref = load()
    if ref.actuators != tuple(actuators):
        raise UserError(f"the gait reference drives {list(ref.actuators)}, not this model's {list(actuators)}: "
                        f"record it again with `bruce-rl mpc --record-reference {DEFAULT_PATH}`")
    if not np.isclose(ref.frequency_hz, frequency_hz):
        raise UserError(f"the gait reference was recorded at {ref.frequency_hz} Hz but the gait clock runs at "
                        f"{frequency_hz} Hz: record it at the clock's frequency (`bruce-rl mpc --record-reference "
                        f"FILE --hz {frequency_hz}`) or set reward_shape.gait_frequency_hz={ref.frequency_hz}")
    return ref


def load(path: str | Path | None = None) -> GaitReference:
    path = Path(path) if path is not None else DEFAULT_PATH
    if not path.is_file():
        raise FileNotFoundError(f"no gait reference at {path}: record one with `bruce-rl mpc --record-reference {path}`")
    with open(path) as f:
        return GaitReference.from_json(json.load(f), where=str(path))


def fit(phase: np.ndarray, q: np.ndarray, harmonics: int) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares Fourier fit of samples ``q[n, motors]`` at phases ``phase[n]``.

    Returns ``(coefficients [2K, motors], mean [motors])``: the constant term is fitted with the
    others (so it does not leak into them) and returned apart.
    """
    A = np.concatenate([np.ones((len(phase), 1)), basis(np.asarray(phase, np.float64), harmonics)], axis=1)
    if len(phase) < A.shape[1]:
        raise ValueError(f"{len(phase)} samples cannot fit {harmonics} harmonics: record a longer run")
    sol, *_ = np.linalg.lstsq(A, np.asarray(q, np.float64), rcond=None)
    return sol[1:], sol[0]
