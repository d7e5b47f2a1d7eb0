"""The paper's experiments (§V-C) as typed scenario configs, and the jobs (single runs) they make.

Values the paper gives are the defaults, cited; ASSUMED marks the rest. Times are seconds of
simulation from the standing keyframe; a push adds to the free joint's world linear velocity
(as the training kicks do, ``env/kicks.py``) right after the control step that ends at
``time_s``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bruce_rl.files import UserError
from bruce_rl.env import kicks
from bruce_rl.env.config import Disturbances
from bruce_rl.evaluation import surfaces as surf

SCENARIOS = ("surfaces", "push", "one_leg", "walking", "sweep", "robustness", "envelope")
#: what a suite runs without ``--only`` (the envelope, beyond the paper, only when asked for)
DEFAULT_SCENARIOS = SCENARIOS[:-1]


@dataclasses.dataclass(frozen=True)
class SurfaceStepping:
    """Table "In-place stepping success" (§V-C-3): stepping in place on each surface (the policy's
    order to step in place: zero velocity, the gait clock running, ``env/gait.py``), success = no
    fall and at least ``min_step_share`` of the clock's touchdowns; and standing at zero command on
    each surface and on the training floor, success = no fall (touchdowns per 10 s reported: a
    policy that stands still makes none)."""

    duration_s: float = 60.0                      # ASSUMED: the paper's MPC lasted 15 min on grass; 60 s here
    surfaces: tuple[str, ...] = ("synthetic_grass", "foam", "smooth_concrete")  # the table's columns
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)   # in place
    min_step_share: float = 0.5                   # ASSUMED: half the 2 x 1.9 touchdowns a second of the clock
    standing_s: float = 20.0                      # ASSUMED: one training episode


@dataclasses.dataclass(frozen=True)
class Push:
    """Fig. "Perturbation disturbance rejection from standstill" (§V-C-2)."""

    name: str = "forward"
    velocity_mps: tuple[float, float] = (0.38, 0.0)   # paper: 0.38 m/s in +x ...
    time_s: float = 0.66                          # ... at t = 0.66 s
    duration_s: float = 8.0                       # paper: steady state 5 s after the push; + margin
    settle_threshold_mps: float = 0.05            # ASSUMED: "steady state" = 0.2-s mean speed below this


#: The forward push of the paper, a backward and two sideways pushes (magnitudes ASSUMED: the paper
#: gives none) and a stronger forward one (beyond the paper).
PUSHES = (Push(), Push("backward", (-0.3, 0.0)), Push("left", (0.0, 0.3)), Push("right", (0.0, -0.3)),
          Push("forward_0.5", (0.5, 0.0)))


@dataclasses.dataclass(frozen=True)
class OneLeg:
    """Fig. "standstill perturbation rejection in sideways" (§V-C-2): after a sideways push the
    left leg stayed in the air for 1.07 s while the right leg balanced. Measured: the longest
    single-foot support after the push."""

    velocity_mps: tuple[float, float] = (0.0, -0.3)   # ASSUMED magnitude, towards the stance (right) leg
    time_s: float = 0.66                          # ASSUMED: the push figure's timing
    duration_s: float = 5.0


@dataclasses.dataclass(frozen=True)
class Walking:
    """§V-C-2 "Walking" and §V-C-4: gait frequency over 10 s of straight walk (set 1.9 Hz, measured
    1.91 Hz on hardware) and peak forward speed (0.18 m/s on hardware)."""

    vx_mps: float | None = None                   # None: the top of the policy's trained vx range
    settle_s: float = 2.0                         # ASSUMED: start-up excluded from the measures
    measure_s: float = 10.0                       # paper: 10 s of straight walk


@dataclasses.dataclass(frozen=True)
class Sweep:
    """Velocity tracking over a command sweep (ASSUMED commands inside the trained ranges)."""

    commands: tuple[tuple[float, float, float], ...] = ((-0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.1, 0.0, 0.0),
                                                        (0.2, 0.0, 0.0), (0.0, 0.1, 0.0), (0.0, 0.0, 0.5))
    duration_s: float = 8.0
    settle_s: float = 2.0


@dataclasses.dataclass(frozen=True)
class Robustness:
    """Survival under the training randomisation (and the stage's kicks), and outside it: pushes
    above the 0.45 m/s training maximum, frictions below what the sole gives (ASSUMED values)."""

    randomized_s: float = 20.0                    # one training episode (EnvConfig.episode_steps)
    push_mps: tuple[float, ...] = (0.55, 0.7, 0.9)   # forward, at the push figure's time
    frictions: tuple[float, ...] = (0.3, 0.2, 0.1)   # with the paper's push, 8 s
    friction_s: float = 8.0


@dataclasses.dataclass(frozen=True)
class Envelope:
    """The push-recovery envelope (beyond the paper): standstill pushes in four directions at rising
    speeds; per direction, the largest speed recovered in every episode at it and below. The
    paper's pushes are four points of it. The ankles alone absorb about 0.26 m/s forward, 0.18
    backward and 0.45 sideways (capture point: CoM 0.355 m high; toe 0.05 m and heel 0.035 m from the
    ankle; the outer sole's edge 0.086 m from the midline)."""

    speeds_mps: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    directions: tuple[tuple[str, tuple[float, float]], ...] = (
        ("forward", (1.0, 0.0)), ("backward", (-1.0, 0.0)), ("left", (0.0, 1.0)), ("right", (0.0, -1.0)))
    time_s: float = 0.66                          # the push figure's time
    duration_s: float = 5.0                       # ASSUMED: a fall after a push comes within 2 s here
    episodes: int = 2                             # per direction and speed (48 runs)


@dataclasses.dataclass(frozen=True)
class Suite:
    name: str = "paper"
    episodes: int = 10
    surfaces: SurfaceStepping = SurfaceStepping()
    pushes: tuple[Push, ...] = PUSHES
    one_leg: OneLeg = OneLeg()
    walking: Walking = Walking()
    sweep: Sweep = Sweep()
    robustness: Robustness = Robustness()
    envelope: Envelope = Envelope()
    videos: bool = True
    mpc_max_s: float = 60.0                       # cap of every MPC run (~3 ms per 2 ms step in Python)


SUITES = ("paper", "quick")


def suite(name: str, episodes: int | None = None) -> Suite:
    """``paper`` (every scenario at the paper's durations) or ``quick`` (CI: short runs, one episode,
    one video, a 3-command sweep)."""
    if name == "paper":
        s = Suite()
    elif name == "quick":
        s = Suite(name="quick", episodes=1, surfaces=SurfaceStepping(duration_s=10.0, standing_s=10.0),
                  pushes=tuple(dataclasses.replace(p, duration_s=5.0) for p in PUSHES),
                  one_leg=OneLeg(duration_s=4.0), walking=Walking(settle_s=1.0, measure_s=5.0),
                  sweep=Sweep(commands=((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), (0.2, 0.0, 0.0)), duration_s=5.0,
                              settle_s=1.5),
                  robustness=Robustness(randomized_s=10.0, push_mps=(0.7,), frictions=(0.2,), friction_s=5.0),
                  envelope=Envelope(speeds_mps=(0.1, 0.3), duration_s=3.0, episodes=1), mpc_max_s=3.0)
    else:
        raise UserError(f"unknown suite {name!r}: choose {' or '.join(SUITES)}")
    if episodes is not None:
        if episodes < 1:
            raise UserError(f"--episodes must be >= 1, got {episodes}")
        s = dataclasses.replace(s, episodes=episodes)
    return s


@dataclasses.dataclass(frozen=True)
class Job:
    """One run: a scenario's episode."""

    scenario: str                                 # one of SCENARIOS
    label: str                                    # e.g. "push/forward"
    episode: int
    duration_s: float
    surface: surf.Surface = surf.TRAINING
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pushes: tuple[tuple[float, float, float], ...] = ()   # (time s, dvx, dvy)
    step_in_place: bool = False                   # the order to step in place (gait clock at zero velocity)
    randomized: bool = False                      # the training randomisation, else the nominal robot
    seed: int = 0
    video: bool = False

    def steps(self, dt: float) -> int:
        return int(round(self.duration_s / dt))

    def push_steps(self, dt: float) -> dict[int, np.ndarray]:
        """Control step (1-based; the push follows it) -> velocity change [2]."""
        out: dict[int, np.ndarray] = {}
        for t, dvx, dvy in self.pushes:
            k = int(round(t / dt))
            out[k] = out.get(k, np.zeros(2)) + np.array([dvx, dvy])
        return out


def training_kicks(dist: Disturbances, duration_s: float, dt: float, seed: int) -> tuple[tuple[float, float, float], ...]:
    """The stage's kicks as explicit pushes ``(time s, dvx, dvy)``, by the environment's rule
    (``env/kicks.py``) on numpy: every kind's kicks in turn, each step's one after the other."""
    rng = np.random.default_rng(seed)
    steps = int(round(duration_s / dt))
    out = []
    for kick in kicks.kinds(dist):
        if not kick.enabled:
            continue
        for k in range(1, steps + 1):
            if kicks.due(kick, k):
                dv = kicks.velocity(kick, rng.uniform, np)
                out.append((k * dt, float(dv[0]), float(dv[1])))
    return tuple(out)


def jobs(s: Suite, walk_vx: float, disturbances: Disturbances, dt: float,
         only: tuple[str, ...] = DEFAULT_SCENARIOS, push_stepping: bool = False) -> list[Job]:
    """Every run of suite ``s``; ``walk_vx`` is the walking command, ``disturbances`` the policy's
    stage's (its kicks in the randomised robustness runs). Seeds differ per job and episode.
    ``push_stepping``: the push and one-leg runs with the order to step in place (the stepping
    gait's recovery from the same pushes; the paper's pushes find the robot standing)."""
    out: list[Job] = []
    n = s.episodes

    def add(**kw):
        out.append(Job(seed=1000 + len(out), **kw))

    if "surfaces" in only:
        for name in s.surfaces.surfaces:
            for e in range(n):
                add(scenario="surfaces", label=f"surfaces/{name}", episode=e, duration_s=s.surfaces.duration_s,
                    surface=surf.SURFACES[name], command=s.surfaces.command, step_in_place=True,
                    video=s.videos and e == 0 and s.name == "paper")
        for name in (surf.TRAINING.name, *s.surfaces.surfaces):
            for e in range(n):
                add(scenario="surfaces", label=f"standing/{name}", episode=e, duration_s=s.surfaces.standing_s,
                    surface=surf.SURFACES[name])
    if "push" in only:
        for p in s.pushes:
            for e in range(n):
                add(scenario="push", label=f"push/{p.name}", episode=e, duration_s=p.duration_s,
                    pushes=((p.time_s, *p.velocity_mps),), step_in_place=push_stepping, video=s.videos and e == 0 and (p.name == "forward" or s.name == "paper"))
    if "one_leg" in only:
        o = s.one_leg
        for e in range(n):
            add(scenario="one_leg", label="one_leg", episode=e, duration_s=o.duration_s,
                pushes=((o.time_s, *o.velocity_mps),), step_in_place=push_stepping, video=s.videos and e == 0 and s.name == "paper")
    if "walking" in only:
        w = s.walking
        vx = walk_vx if w.vx_mps is None else w.vx_mps
        for e in range(n):
            add(scenario="walking", label="walking", episode=e, duration_s=w.settle_s + w.measure_s,
                command=(vx, 0.0, 0.0), video=s.videos and e == 0 and s.name == "paper")
    if "sweep" in only:
        for c in s.sweep.commands:
            for e in range(max(1, n // 3)):
                add(scenario="sweep", label=f"sweep/{c[0]:+.2f},{c[1]:+.2f},{c[2]:+.2f}", episode=e,
                    duration_s=s.sweep.duration_s, command=tuple(c))
    if "robustness" in only:
        r = s.robustness
        for e in range(n):
            seed = 5000 + e
            add(scenario="robustness", label="robustness/training_randomization", episode=e,
                duration_s=r.randomized_s, randomized=True,
                pushes=training_kicks(disturbances, r.randomized_s, dt, seed))
        p0 = s.pushes[0]
        for v in r.push_mps:
            for e in range(max(1, n // 2)):
                add(scenario="robustness", label=f"robustness/push_{v:g}mps", episode=e, duration_s=p0.duration_s,
                    pushes=((p0.time_s, v, 0.0),))
        for mu in r.frictions:
            for e in range(max(1, n // 2)):
                add(scenario="robustness", label=f"robustness/friction_{mu:g}", episode=e, duration_s=r.friction_s,
                    surface=surf.with_friction(surf.TRAINING, mu), pushes=((p0.time_s, *p0.velocity_mps),))
    if "envelope" in only:
        env_ = s.envelope
        for name, (ux, uy) in env_.directions:
            for v in env_.speeds_mps:
                for e in range(env_.episodes):
                    add(scenario="envelope", label=f"envelope/{name}/{v:g}", episode=e, duration_s=env_.duration_s,
                        pushes=((env_.time_s, ux * v, uy * v),))
    return out
