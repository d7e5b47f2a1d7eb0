"""Runs the jobs of a suite and records their trajectories at the control rate (50 Hz).

RL policies run through ``LocomotionEnv`` itself (one observation builder, with its latency,
filters and noise, for training, evaluation and deployment): the jobs share one batch of
"slots", each slot running its jobs one after the other, so the whole suite costs one compile of
the batched step (~20 s here) however many scenarios it holds. Per job, on top of the env:

* the command (and the order to step in place) is written into ``EnvState`` before every step
  (the env would resample it);
* pushes are added to the free joint's linear velocity after the step that ends at their time;
* the floor's contact parameters are per slot, part of the slot's robot
  (``LocomotionEnv.with_floor``), so surfaces run on every engine;
* nominal jobs start the nominal robot (``LocomotionEnv.nominal_randomization``), randomised
  ones a drawn robot, each through ``LocomotionEnv.start``.

The env is built with its kicks off (the randomised robustness jobs get the stage's kicks as
explicit pushes, ``scenarios.training_kicks``) and an episode longer than any job (no timeout).

The model-based baseline (``--controller mpc``) runs in a plain MuJoCo C loop at 500 Hz, sampled
every 10 physics steps, with the same pushes, surfaces and fall test, on the simulator's state
(``state="true"``) or on the state estimated from the IMU and encoders with the policy's sensor
model (``state="estimated"``, ``mpc_sensor_model``).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from bruce_rl.engines.base import write_fields
from bruce_rl.env import termination
from bruce_rl.env.config import EnvConfig
from bruce_rl.env.locomotion import LocomotionEnv, robot
from bruce_rl.evaluation import metrics
from bruce_rl.evaluation import surfaces as surf
from bruce_rl.evaluation.scenarios import Job


def say(message: str) -> None:
    """Progress to the screen, flushed (the output is often a log file)."""
    print(message, flush=True)


#: A slot's floor as one row: friction [3], solref [2], solimp [5]; NaN friction = the model's own.
FLOOR_SIZE = 10


def floor_row(surface: surf.Surface) -> np.ndarray:
    if surface.name == surf.TRAINING.name:
        return np.full(FLOOR_SIZE, np.nan, np.float32)
    return np.asarray([*surface.friction, *surface.solref, *surface.solimp], np.float32)


def floor_is_custom(row):
    return ~jnp.isnan(row[0])


@dataclasses.dataclass
class Trajectory:
    """One job's record: sample 0 is the start, sample k follows control step k (``t = k dt``)."""

    job: Job
    dt: float
    qpos: np.ndarray             # [T, nq] the whole configuration (videos); the base: ``base_pos``, ``base_quat``
    vel: np.ndarray              # [T, 6] free joint velocity after the step's push (world linear, local angular)
    contact: np.ndarray          # [T, 2] touch sensor > 1 N, right, left
    sensor_vel: np.ndarray       # [T, 3] MuJoCo's base_linvel sensor at the end of the step (before its push)
    fell_at: float | None        # s; None: no fall within the job (or the controller's failure time)
    base_qadr: int               # qpos address of the free joint (model.joint("floating_base").qposadr)
    engine: str = "mujoco"
    solver_fallbacks: int = 0    # the MPC's control ticks whose QP had no solution and fell back (control/wbc.py)
    state: str | None = None     # the MPC's: "true" (the simulator's state) or "estimated" (IMU + encoders)
    estimate: dict | None = None  # state "estimated": its error against the truth (estimator.EstimateError.summary)
    wall_s: float = 0.0          # the plain MuJoCo C loops' wall time for the job

    @property
    def t(self) -> np.ndarray:
        return np.arange(len(self.qpos)) * self.dt

    @property
    def base_pos(self) -> np.ndarray:
        """[T, 3] world position of the base."""
        return self.qpos[:, self.base_qadr:self.base_qadr + 3]

    @property
    def base_quat(self) -> np.ndarray:
        """[T, 4] base orientation, w x y z."""
        return self.qpos[:, self.base_qadr + 3:self.base_qadr + 7]


def eval_config(cfg: EnvConfig, longest_steps: int) -> EnvConfig:
    """The policy's config for evaluation: what reaches the observation (history, scales, filters,
    noise, latency) unchanged; kicks off (jobs push explicitly), flat floor, no timeout."""
    return dataclasses.replace(cfg, terrain="flat", episode_steps=longest_steps + 10,
                               disturbances=dataclasses.replace(cfg.disturbances, kicks=False, small_kicks=False))


class Runner:
    """The batched step, restart and reset of ``nslots`` environments (``step``, ``restart``,
    ``reset``, each compiled once), and ``run``, which runs jobs through them."""

    def __init__(self, env: LocomotionEnv, policy: Callable | None, nslots: int):
        self.env, self.n = env, nslots
        self.dt = env.cfg.control_dt_s
        dadr = env.base_dadr
        touch = jax.vmap(lambda sd: jnp.concatenate([env.sensor(sd, f"foot_touch_{s}") for s in "rl"]))
        base_linvel = jax.vmap(lambda sd: env.sensor(sd, "base_linvel"))
        act = policy if policy is not None else (lambda obs: jnp.zeros((obs.shape[0], env.action_size)))

        def step(state, command, order, dv):
            state = dataclasses.replace(state, command=command, step_order=order)
            state = jax.vmap(env.step)(state, act(state.obs))
            qvel = state.physics.qvel.at[:, dadr:dadr + 2].add(dv)
            state = dataclasses.replace(state, physics=dataclasses.replace(state.physics, qvel=qvel))
            contact = touch(state.physics.sensordata) > metrics.CONTACT_N
            sensor_vel = base_linvel(state.physics.sensordata)
            return state, (state.physics.qpos, qvel[:, dadr:dadr + 6], contact, sensor_vel, state.metrics["fell"] > 0)

        def begin_one(key, nominal, floor, command, order):
            k_rnd, k_start = jax.random.split(key)
            drawn = env.randomize(k_rnd)
            rnd = jax.tree_util.tree_map(lambda n, r: jnp.where(nominal, n, r), env.nominal_randomization(), drawn)
            custom = env.with_floor(rnd, floor[:3], floor[3:5], floor[5:])
            rnd = jax.tree_util.tree_map(lambda c, r: jnp.where(floor_is_custom(floor), c, r), custom, rnd)
            return env.start(k_start, rnd, command, order)

        def restart(state, mask, keys, nominal, floors, command, order):
            fresh = jax.vmap(begin_one)(keys, nominal, floors, command, order)
            return jax.tree_util.tree_map(
                lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), fresh, state)

        self.step, self.restart = jax.jit(step), jax.jit(restart)
        self.reset = jax.jit(jax.vmap(env.reset))
        self.touch0 = np.asarray(touch(env.sensordata0[None]))[0] > metrics.CONTACT_N

    def run(self, jobs: list[Job], progress: Callable[[str], None] | None = None) -> list[Trajectory]:
        progress = progress or say
        batch = _Batch(self, jobs)
        batch.begin(range(self.n), 0)
        t0, last = time.time(), time.time()
        while batch.running():
            batch.step()
            if time.time() - last > 10:
                last = time.time()
                progress(f"  [eval {self.env.engine.name}] step {batch.g}/{batch.total}, {batch.done}/{len(jobs)} "
                         f"runs done, {time.time() - t0:.0f} s")
        return [o for o in batch.out if o is not None]


def _schedule(jobs: list[Job], n: int, dt: float) -> tuple[list[list[int]], int]:
    """Each slot's queue of job indices, longest job first onto the least loaded slot (LPT: the
    suite lasts about its longest job), and the longest slot's steps."""
    queues: list[list[int]] = [[] for _ in range(n)]
    load = np.zeros(n)
    for i in sorted(range(len(jobs)), key=lambda i: -jobs[i].steps(dt)):
        s = int(np.argmin(load))
        queues[s].append(i)
        load[s] += jobs[i].steps(dt)
    return queues, int(load.max())


class _Batch:
    """One ``Runner.run``: the job each slot runs (``current``; -1 once its queue is empty), the
    running jobs' records (``bufs``, by job index) and the finished trajectories (``out``)."""

    def __init__(self, runner: Runner, jobs: list[Job]):
        n = runner.n
        self.runner, self.jobs, self.dt = runner, jobs, runner.dt
        self.queues, self.total = _schedule(jobs, n, self.dt)
        self.out: list[Trajectory | None] = [None] * len(jobs)
        self.current = [-1] * n
        self.start = np.zeros(n, int)       # the global step at which each slot's job began
        self.bufs: dict[int, dict] = {}
        self.state = runner.reset(jax.random.split(jax.random.PRNGKey(0), n))
        self.command = np.zeros((n, 3), np.float32)
        self.order = np.zeros(n, bool)              # stepping in place ordered
        self.floors = np.zeros((n, FLOOR_SIZE), np.float32)
        self.g = 0                          # global control steps so far
        self.done = 0

    def running(self) -> bool:
        return any(c >= 0 for c in self.current)

    def begin(self, slots, g: int) -> None:
        """Start the next job of each of ``slots`` at global step ``g`` (one batched restart)."""
        n, env = self.runner.n, self.runner.env
        mask = np.zeros(n, bool)
        keys = np.zeros((n, 2), np.uint32)
        nominal = np.ones(n, bool)
        for s in slots:
            if not self.queues[s]:
                self.current[s] = -1
                continue
            i = self.queues[s].pop(0)
            j = self.jobs[i]
            self.current[s], self.start[s], mask[s] = i, g, True
            keys[s] = np.asarray(jax.random.PRNGKey(j.seed))
            nominal[s] = not j.randomized
            self.command[s] = j.command
            self.order[s] = j.step_in_place
            self.floors[s] = floor_row(j.surface)
            T = j.steps(self.dt) + 1
            self.bufs[i] = {"qpos": np.zeros((T, env.model.nq), np.float32), "vel": np.zeros((T, 6), np.float32),
                            "contact": np.zeros((T, 2), bool), "sensor_vel": np.zeros((T, 3), np.float32), "k": 1,
                            "fell": None, "push": j.push_steps(self.dt)}
        if mask.any():
            self.state = self.runner.restart(self.state, jnp.asarray(mask), jnp.asarray(keys), jnp.asarray(nominal),
                                             jnp.asarray(self.floors), jnp.asarray(self.command),
                                             jnp.asarray(self.order))
            q = np.asarray(self.state.physics.qpos)
            for s in np.flatnonzero(mask):
                b = self.bufs[self.current[s]]
                b["qpos"][0], b["contact"][0] = q[s], self.runner.touch0

    def step(self) -> None:
        """One batched control step: record it, end the jobs that fell or are complete, start the
        next ones on their slots."""
        n = self.runner.n
        dv = np.zeros((n, 2), np.float32)
        for s in range(n):
            if self.current[s] >= 0:
                dv[s] = self.bufs[self.current[s]]["push"].get(self.g - self.start[s] + 1, 0.0)
        self.state, rec = self.runner.step(self.state, jnp.asarray(self.command), jnp.asarray(self.order),
                                           jnp.asarray(dv))
        qpos, vel, contact, svel, fell = map(np.asarray, rec)
        self.g += 1
        ended = []
        for s in range(n):
            i = self.current[s]
            if i < 0:
                continue
            b = self.bufs[i]
            k = b["k"]
            if fell[s]:
                b["fell"] = k * self.dt   # the env has already reset this slot: sample k is not recorded
            else:
                b["qpos"][k], b["vel"][k], b["contact"][k], b["sensor_vel"][k] = qpos[s], vel[s], contact[s], svel[s]
                b["k"] = k + 1
            if fell[s] or b["k"] == len(b["qpos"]):
                self.finish(i)
                ended.append(s)
        if ended:
            self.begin(ended, self.g)

    def finish(self, i: int) -> None:
        b = self.bufs.pop(i)
        k, env = b["k"], self.runner.env
        self.out[i] = Trajectory(self.jobs[i], self.dt, b["qpos"][:k], b["vel"][:k], b["contact"][:k],
                                 b["sensor_vel"][:k], b["fell"], env.base_qadr, env.engine.name)
        self.done += 1


def run_policy(env: LocomotionEnv, policy: Callable | None, jobs: list[Job], max_slots: int = 48,
               progress: Callable[[str], None] | None = None) -> list[Trajectory]:
    """All ``jobs`` in one batch of slots (enough that the longest job sets the wall time)."""
    progress = progress or say
    dt = env.cfg.control_dt_s
    total = sum(j.steps(dt) for j in jobs)
    longest = max(j.steps(dt) for j in jobs)
    nslots = int(min(len(jobs), max_slots, max(1, np.ceil(total / longest))))
    progress(f"  [eval {env.engine.name}] {len(jobs)} runs, {total * dt:.0f} s simulated, {nslots} parallel slots "
             f"(compiling the batched step first)")
    return Runner(env, policy, nslots).run(jobs, progress)


# ---------------------------------------------------------------------- model-based baseline
def mpc_model(job: Job, cfg: EnvConfig, nominal: mujoco.MjModel) -> mujoco.MjModel:
    """The MPC's model for ``job``: a copy of ``nominal`` (the torque-actuated robot) with the job's
    floor and, for a randomised job, the robot the policy's run of it meets: its seed's draw
    (``LocomotionEnv.randomize``, split as ``Runner``'s ``begin_one`` splits it), all but the servo
    gains, which torque sources do not have."""
    model = copy.deepcopy(nominal)
    if job.randomized:
        env, rnd = _policy_draw(job, cfg)
        write_fields(model, env.model_fields(rnd))
    surf.apply(model, job.surface)
    return model


def _policy_draw(job: Job, cfg: EnvConfig):
    """``(env, Randomized)``: the robot the policy's run of the randomised ``job`` meets."""
    env = LocomotionEnv.from_config(eval_config(cfg, 0))   # the process keeps it: built once
    k_rnd, _ = jax.random.split(jax.random.PRNGKey(job.seed))
    return env, env.randomize(k_rnd)


MPC_STATES = ("true", "estimated")


def mpc_sensor_model(job: Job, cfg: EnvConfig):
    """The sensors the policy's run of ``job`` reads, for the MPC's estimator: the uniform noise
    ``obs_noise`` (``x 9.81`` on the accelerometer), the IMU's tilt and displacement of the job's
    robot (none on the nominal robot, ``LocomotionEnv.nominal_randomization``; a randomised job's
    seed's draw) and the observation delay ``latency.obs_delay_std_s`` drawn once per policy step,
    seeded by the job."""
    from bruce_rl.control.estimator import SensorNoise

    tilt = offset = (0.0, 0.0, 0.0)
    if job.randomized:
        _, rnd = _policy_draw(job, cfg)
        tilt = tuple(float(x) for x in np.asarray(rnd.imu_tilt))
        offset = tuple(float(x) for x in np.asarray(rnd.imu_offset))
    return SensorNoise(uniform=cfg.disturbances.obs_noise, imu_tilt_rad=cfg.disturbances.imu_tilt_rad,
                       seed=job.seed, tilt=tilt, imu_offset_m=offset, delay_std_s=cfg.latency.obs_delay_std_s,
                       delay_period_s=cfg.control_dt_s)


def run_mpc(jobs: list[Job], max_s: float, cfg: EnvConfig, progress: Callable[[str], None] | None = None,
            state: str = "true") -> list[Trajectory]:
    """The model-based baseline (``bruce_rl.control``) through the same jobs, one at a time, each
    capped at ``max_s``. A randomised job's robot is the one the policy's run of it meets (masses,
    CoM, foot contacts, constraint stiffness and backlash of its seed's draw, written into the MPC's
    torque-actuated model); the servo gains do not apply to torque sources. ``state``: what the
    controller reads, the simulator's state ("true") or the estimator's ("estimated",
    ``control/estimator.py``, from the sensors of ``mpc_sensor_model``; the fall test, the pushes
    and the recorded trajectory stay the simulator's)."""
    from bruce_rl.control.controller import Controller, ControllerConfig
    from bruce_rl.control.closed_loop import make_sim
    from bruce_rl.control.estimator import EstimateError, EstimatorConfig, SensedState
    from bruce_rl.files import UserError

    if state not in MPC_STATES:
        raise UserError(f"the MPC's state must be one of {', '.join(MPC_STATES)}, got {state!r}")
    progress = progress or say
    nominal, _ = make_sim()
    out = []
    for j in jobs:
        model = mpc_model(j, cfg, nominal)
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        sensed = errors = None
        if state == "estimated":
            mujoco.mj_forward(model, data)      # the sensors at the keyframe, for the estimator's start
            sensed = SensedState(model, data, EstimatorConfig(), mpc_sensor_model(j, cfg))
            errors = EstimateError(model)
        ctl = Controller(ControllerConfig()).reset(model, data if sensed is None else sensed.seen)

        def tick():
            if sensed is None:
                data.ctrl[:] = ctl.control(model, data, j.command)
            else:
                seen = sensed.update(data, ctl.stance_feet)
                data.ctrl[:] = ctl.control(model, seen, j.command, touch=sensed.touch())
                sensed.applied(ctl)
                errors.add(seen, data)

        rec = _sim_job(model, data, j, max_s, cfg, physics_tick=tick)
        fallbacks = ctl.fallbacks
        n_fallbacks = sum(sum(f.values()) for f in fallbacks.values())
        estimate = errors.summary() if errors is not None else None
        out.append(dataclasses.replace(rec, engine="mpc", solver_fallbacks=n_fallbacks, state=state, estimate=estimate))
        end = "no fall" if rec.fell_at is None else f"fell at {rec.fell_at:.2f} s"
        solver = f", QP fallbacks {fallbacks}" if n_fallbacks else ""
        seen = "" if estimate is None else (f", estimate error tilt {estimate['estimate_tilt_deg_rms']:.2f} deg RMS, "
                                            f"velocity {estimate['estimate_velocity_rms']:.3f} m/s RMS")
        progress(f"  [eval mpc, {state} state] {j.label} #{j.episode}: {end}{solver}{seen} "
                 f"({rec.wall_s:.0f} s wall)")
    return out


def sampling_model(job: Job, cfg: EnvConfig) -> tuple[mujoco.MjModel, np.ndarray]:
    """``(model, q_nom)`` for the sampling oracle's run of ``job``: the robot the policy's run of it
    meets, position-actuated as the policy's (its backlash, and for a randomised job its seed's draw
    of masses, CoM, servo gains, feet and constraints), on the job's floor."""
    bm = robot(eval_config(cfg, 0))
    model = copy.deepcopy(bm.model)
    if job.randomized:
        env, rnd = _policy_draw(job, cfg)
        write_fields(model, env.model_fields(rnd))
    surf.apply(model, job.surface)
    return model, bm.q_nom


def run_sampling(jobs: list[Job], max_s: float, cfg: EnvConfig, progress: Callable[[str], None] | None = None,
                 config=None) -> list[Trajectory]:
    """The predictive-sampling oracle (``control/sampling.py``: the exact model, the true state, no
    latency) through zero-command jobs, one at a time, each capped at ``max_s``; episode e of a job
    seeds the sampler with e (its only randomness on a nominal robot)."""
    from bruce_rl.control.sampling import PredictiveSampler, SamplingConfig
    from bruce_rl.files import UserError

    moving = sorted({j.scenario for j in jobs if any(j.command) or j.step_in_place})
    if moving:
        raise UserError(f"the sampling oracle plans standing balance (zero command), but scenarios "
                        f"{', '.join(moving)} command motion: run it with --only push,envelope,one_leg")
    progress = progress or say
    config = config or SamplingConfig()
    out = []
    for j in jobs:
        model, q_nom = sampling_model(j, cfg)
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        sampler = PredictiveSampler(model, q_nom, cfg.control_dt_s, dataclasses.replace(config, seed=j.episode))
        sampler.reset(data)

        def tick():
            data.ctrl[:] = sampler.act(data)

        try:
            rec = _sim_job(model, data, j, max_s, cfg, control_tick=tick)
        finally:
            sampler.close()
        out.append(dataclasses.replace(rec, engine="sampling", state="true"))
        end = "no fall" if rec.fell_at is None else f"fell at {rec.fell_at:.2f} s"
        progress(f"  [eval sampling oracle] {j.label} #{j.episode}: {end} ({sampler.decisions} plans, "
                 f"{rec.wall_s:.0f} s wall)")
    return out


def _sim_job(model: mujoco.MjModel, data: mujoco.MjData, j: Job, max_s: float, cfg: EnvConfig,
             physics_tick: Callable[[], None] | None = None,
             control_tick: Callable[[], None] | None = None) -> Trajectory:
    """Job ``j`` (capped at ``max_s``) in a plain MuJoCo C loop from ``data``: ``control_tick`` sets
    ``data.ctrl`` once per control step, ``physics_tick`` once per physics step; the job's pushes
    after the control step that ends at their time; the environment's fall test at the policy's
    limits; recorded at the control rate (``engine`` "mujoco": callers name their controller)."""
    dt = cfg.control_dt_s
    sub = int(round(dt / model.opt.timestep))
    steps = min(j.steps(dt), int(round(max_s / dt)))
    pushes = j.push_steps(dt)
    touch = [model.sensor(f"foot_touch_{s}").id for s in "rl"]
    root = model.joint("floating_base")
    qa, da = int(root.qposadr[0]), int(root.dofadr[0])
    qpos = np.zeros((steps + 1, model.nq), np.float32)
    vel = np.zeros((steps + 1, 6), np.float32)
    contact = np.zeros((steps + 1, 2), bool)
    svel = np.zeros((steps + 1, 3), np.float32)

    def record(k):
        qpos[k], vel[k] = data.qpos, data.qvel[da:da + 6]
        contact[k] = [data.sensordata[model.sensor_adr[i]] > metrics.CONTACT_N for i in touch]

    mujoco.mj_forward(model, data)
    record(0)
    fell, k, t0 = None, 0, time.time()
    for k in range(1, steps + 1):
        if control_tick is not None:
            control_tick()
        for _ in range(sub):
            if physics_tick is not None:
                physics_tick()
            mujoco.mj_step(model, data)
        svel[k] = data.sensor("base_linvel").data
        if k in pushes:
            data.qvel[da:da + 2] += pushes[k]
        mujoco.mj_forward(model, data)
        if termination.sim_fallen(data, cfg):   # the environment's fall test, at the policy's limits
            fell = k * dt
            break
        record(k)
    n = k + 1 if fell is None else k
    return Trajectory(dataclasses.replace(j, duration_s=steps * dt), dt, qpos[:n], vel[:n], contact[:n], svel[:n],
                      fell, qa, wall_s=time.time() - t0)
