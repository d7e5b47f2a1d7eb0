"""Predictive sampling: a receding-horizon planner that uses the simulator itself as its model.

Not a controller for the robot: an **oracle** that answers "can this body do it at all?" for a
balance scenario (a standstill push, the envelope), with the exact model, the true state and no
latency. Where it recovers a push, the push is physically recoverable on this model with these
servos (kp, kv, force limits, joint ranges) and a learner that does not has a learning problem;
where it does not, the target may be beyond the model (or beyond this planner: a lower bound).

The method is MJPC's predictive sampling (Howell et al. 2022, "Predictive Sampling: Real-time
Behaviour Synthesis with MuJoCo"): the plan is a piecewise-linear spline of motor targets, knots
every ``knot_s`` over ``horizon_s``; every ``decide_steps`` control steps it draws ``population``
Gaussian perturbations of the plan (the unperturbed plan among them), rolls each out from the
current state with ``mujoco.rollout`` (multi-threaded MuJoCo C), keeps the cheapest and shifts it
forward in time. Motor targets are held for a control period (50 Hz), as the policy's are.

The cost per physics step over the horizon (``SamplingConfig``, all ASSUMED, chosen so that standing
still costs ~0):

    c = w_h (h - h_0)^2 + w_tilt (1 + g_z) + w_cp |x_cp - x_feet|^2 + w_v |v_com|^2

with h the base height (h_0 at the start), g_z the projected gravity's z (-1 upright), x_cp = x_com +
v_com sqrt(z_com / g) the instantaneous capture point and x_feet the feet's midpoint, all
horizontal; a step at which the robot has fallen (``fall_tilt_rad``, stricter than the
environment's test so that the planner keeps a margin; base below ``fall_height_m``, or a diverged
simulation) costs ``w_fall`` for the rest of the horizon. Plus ``w_u`` mean((u - q_nom)^2).
"""

from __future__ import annotations

import dataclasses
import os

import mujoco
import mujoco.rollout as mj_rollout
import numpy as np

from bruce_rl.env import termination
from bruce_rl.env.observation import projected_gravity
from bruce_rl.files import UserError

#: Arm actuators' name prefixes: their perturbations are ``arm_sigma_factor`` times the legs'.
ARM_PREFIXES = ("shoulder", "elbow")
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    population: int = 64               # rollouts per decision (the unperturbed plan is one of them)
    horizon_s: float = 0.8             # a zero-action robot falls ~0.65 s after a 0.38 m/s push
    knot_s: float = 0.1
    decide_steps: int = 2              # control steps between decisions (40 ms)
    sigma_rad: float = 0.1             # perturbation of each knot, leg motors
    arm_sigma_factor: float = 2.0
    w_height: float = 100.0
    w_tilt: float = 20.0
    w_capture_point: float = 200.0
    w_velocity: float = 2.0
    w_fall: float = 50.0
    w_control: float = 0.1
    fall_tilt_rad: float = 0.6
    fall_height_m: float = 0.2
    seed: int = 0
    nthread: int | None = None         # mujoco.rollout's threads (None: one per core)

    def __post_init__(self) -> None:
        if self.population < 2:
            raise UserError(f"population must be >= 2 (the plan and at least one perturbation), got {self.population}")
        if not (0 < self.knot_s <= self.horizon_s):
            raise UserError(f"need 0 < knot_s <= horizon_s, got knot_s {self.knot_s}, horizon_s {self.horizon_s}")
        if self.decide_steps < 1 or self.sigma_rad < 0:
            raise UserError(f"decide_steps must be >= 1 and sigma_rad >= 0, got {self.decide_steps}, {self.sigma_rad}")


def spline(knots: np.ndarray, t: np.ndarray, knot_s: float) -> np.ndarray:
    """Piecewise-linear interpolation of ``knots [P, K, nu]`` (at 0, knot_s, ...) at times ``t [T]``
    (clamped to the last knot) -> ``[P, T, nu]``."""
    k = knots.shape[1]
    w = np.clip(np.asarray(t, float) / knot_s, 0.0, k - 1)
    i0 = np.floor(w).astype(int)
    i1 = np.minimum(i0 + 1, k - 1)
    f = (w - i0)[None, :, None]
    return knots[:, i0] * (1.0 - f) + knots[:, i1] * f


class PredictiveSampler:
    """The planner over ``model`` (position-actuated: its controls are motor targets) at the
    control period ``control_dt_s``; ``q_nom`` the standing targets (the first plan and the
    control cost's centre). ``act(data)`` once per control step returns the targets to hold."""

    SENSORS = ("base_pos", "imu_quat", "com_pos", "com_linvel", "foot_pos_l", "foot_pos_r")

    def __init__(self, model: mujoco.MjModel, q_nom: np.ndarray, control_dt_s: float,
                 config: SamplingConfig = SamplingConfig()):
        missing = [s for s in self.SENSORS if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, s) < 0]
        if missing:
            raise UserError(f"the sampling planner reads sensors {', '.join(missing)}, which this model lacks: "
                            f"build it with bruce_rl.model.build")
        self.model, self.config = model, config
        self.q_nom = np.asarray(q_nom, float)
        self.per_control = int(round(control_dt_s / model.opt.timestep))
        self.control_dt_s = control_dt_s
        self.nstep = int(round(config.horizon_s / model.opt.timestep))
        self.knots = int(round(config.horizon_s / config.knot_s)) + 1
        # zero-order hold at the control rate: physics step i uses the spline at its control tick
        self._t_hold = (np.arange(self.nstep) // self.per_control) * control_dt_s
        arm = np.array([model.actuator(i).name.split("_")[0] in ARM_PREFIXES for i in range(model.nu)])
        self.sigma = np.where(arm, config.arm_sigma_factor, 1.0) * config.sigma_rad
        self.lo, self.hi = model.actuator_ctrlrange[:, 0].copy(), model.actuator_ctrlrange[:, 1].copy()
        self._adr = {s: (int(model.sensor(s).adr[0]), int(model.sensor(s).dim[0])) for s in self.SENSORS}
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        nthread = config.nthread or os.cpu_count() or 1
        self._datas = [mujoco.MjData(model) for _ in range(nthread)]
        self._pool = mj_rollout.Rollout(nthread=nthread)
        self.decisions = 0

    def reset(self, data: mujoco.MjData) -> PredictiveSampler:
        """Start from ``data``'s state: the plan holds ``q_nom``, the height reference is the base's now."""
        mujoco.mj_forward(self.model, data)
        self.h0 = float(data.sensor("base_pos").data[2])
        self.plan = np.tile(self.q_nom, (1, self.knots, 1))
        self.rng = np.random.default_rng(self.config.seed)
        self._tick, self._best, self.decisions = 0, self.plan, 0
        return self

    def _sensor(self, sd: np.ndarray, name: str) -> np.ndarray:
        a, k = self._adr[name]
        return sd[..., a:a + k]

    def cost(self, state: np.ndarray, sensordata: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """The cost ``[P]`` of rollouts (``mujoco.rollout``'s ``state [P, T, ns]``, ``sensordata [P, T, nsd]``)
        under ``controls [P, T, nu]``: the module docstring's running cost, averaged over the horizon."""
        c = self.config
        h = self._sensor(sensordata, "base_pos")[..., 2]
        gz = projected_gravity(self._sensor(sensordata, "imu_quat"), np)[..., 2]     # -1 upright
        com = self._sensor(sensordata, "com_pos")
        v = self._sensor(sensordata, "com_linvel")[..., :2]
        feet = 0.5 * (self._sensor(sensordata, "foot_pos_l")[..., :2] + self._sensor(sensordata, "foot_pos_r")[..., :2])
        time_constant = np.sqrt(np.maximum(com[..., 2], 1e-3) / GRAVITY)     # of the linear inverted pendulum
        cp = com[..., :2] + v * time_constant[..., None]
        t = state[..., 0]
        # MuJoCo resets a diverged simulation (time goes back): a fall from there on
        reset = np.concatenate([np.zeros((len(t), 1), bool), np.diff(t, axis=1) <= 0], axis=1)
        limits = termination.Limits(c.fall_height_m, c.fall_tilt_rad)
        down = termination.fallen(h, gz, limits, np) | ~np.isfinite(h) | reset
        down = np.cumsum(down, axis=1) > 0
        run = (c.w_height * (h - self.h0) ** 2 + c.w_tilt * (1.0 + gz)
               + c.w_capture_point * np.sum((cp - feet) ** 2, -1) + c.w_velocity * np.sum(v ** 2, -1))
        run = np.where(down | ~np.isfinite(run), c.w_fall, run)
        return run.mean(axis=1) + c.w_control * ((controls - self.q_nom) ** 2).mean(axis=(1, 2))

    def _decide(self, data: mujoco.MjData) -> None:
        c = self.config
        s0 = np.empty(mujoco.mj_stateSize(self.model, self._spec))
        mujoco.mj_getState(self.model, data, s0, self._spec)
        cand = self.plan + self.sigma * self.rng.standard_normal((c.population, self.knots, self.model.nu))
        cand[0] = self.plan[0]
        cand = np.clip(cand, self.lo, self.hi)
        u = spline(cand, self._t_hold, c.knot_s)
        state, sd = self._pool.rollout(self.model, self._datas, np.tile(s0, (c.population, 1)), u, nstep=self.nstep)
        best = int(np.argmin(self.cost(state, sd, u)))
        self._best = cand[best:best + 1]
        self.decisions += 1

    def act(self, data: mujoco.MjData) -> np.ndarray:
        """The motor targets ``[nu]`` for the control step that starts at ``data``'s state."""
        d = self.config.decide_steps
        if self._tick % d == 0:
            if self._tick:                  # shift the plan by the decision period
                self.plan = spline(self._best, np.arange(self.knots) * self.config.knot_s + d * self.control_dt_s,
                                   self.config.knot_s)
            self._decide(data)
        u = spline(self._best, np.array([(self._tick % d) * self.control_dt_s]), self.config.knot_s)[0, 0]
        self._tick += 1
        return u

    def close(self) -> None:
        self._pool.close()


def recovery_states(model: mujoco.MjModel, q_nom: np.ndarray, pushes, control_dt_s: float = 0.02,
                    settle_s: float = 0.3, record_s: float = 1.5, hold_s: float = 1.5,
                    config: SamplingConfig = SamplingConfig(), progress=print) -> dict[str, np.ndarray]:
    """States of the oracle's recoveries from standstill pushes, for episodes that start inside one
    (``EnvConfig.start_states``). For each ``(dvx, dvy)`` of ``pushes`` (m/s): stand ``settle_s``
    holding ``q_nom``, push the base, let the sampler recover; record every control step of the
    first ``record_s`` after the push (``qpos``, ``qvel``, the targets ``ctrl`` held during the step
    that led there, ``since_push_s``, ``push``) and keep the run only if the robot is still up
    ``hold_s`` later. Returns those arrays stacked over the kept runs' steps, and ``kept [R]``."""
    root = model.joint("floating_base").dofadr[0]
    per = int(round(control_dt_s / model.opt.timestep))
    out = {k: [] for k in ("qpos", "qvel", "ctrl", "since_push_s", "push")}
    kept = []
    for i, dv in enumerate(pushes):
        d = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, d, model.key("home").id)
        d.ctrl[:] = q_nom
        for _ in range(int(round(settle_s / model.opt.timestep))):
            mujoco.mj_step(model, d)
        d.qvel[root:root + 2] += dv
        sampler = PredictiveSampler(model, q_nom, control_dt_s, dataclasses.replace(config, seed=config.seed + i))
        sampler.reset(d)
        run = {k: [] for k in out}
        up = True
        try:
            for k in range(int(round((record_s + hold_s) / control_dt_s))):
                d.ctrl[:] = sampler.act(d)
                for _ in range(per):
                    mujoco.mj_step(model, d)
                if d.sensor("base_pos").data[2] < config.fall_height_m or not np.isfinite(d.qpos).all() \
                        or d.time < settle_s:          # MuJoCo reset a diverged simulation
                    up = False
                    break
                if k * control_dt_s < record_s:
                    for key, value in (("qpos", d.qpos), ("qvel", d.qvel), ("ctrl", d.ctrl),
                                       ("since_push_s", (k + 1) * control_dt_s), ("push", dv)):
                        run[key].append(np.array(value, np.float32))
        finally:
            sampler.close()
        kept.append(up)
        progress(f"  recovery {i + 1}/{len(pushes)}: push ({dv[0]:+.2f}, {dv[1]:+.2f}) m/s: "
                 f"{'kept' if up else 'fell, dropped'} ({sampler.decisions} plans)")
        if up:
            for key in out:
                out[key].extend(run[key])
    if not any(kept):
        raise UserError("the sampling oracle recovered none of the pushes: no states to write (smaller pushes, "
                        "or a larger SamplingConfig.population)")
    res = {k: np.stack(v) for k, v in out.items()}
    res["kept"] = np.array(kept)
    return res
