"""Typed configuration of the locomotion environment, the paper's values as defaults (§IV).

Table references: [P] "Parameter specifications for final-stage balancing"; [R] "Reward Term
Formulations for Final-Stage Locomotion". Values the paper does not give are marked ASSUMED.
"""

from __future__ import annotations

import dataclasses

from bruce_rl.env.gait import Gait
from bruce_rl.env.observation import GYRO


@dataclasses.dataclass(frozen=True)
class Randomization:
    """Domain randomisation, resampled at every episode reset ([P] "Domain randomization").

    The terrain (stages with ``terrain="rough"``) is redrawn per episode as well: a height of the
    bumps and a patch of the model's height field (see ``LocomotionEnv``).
    """

    mass_scale: tuple[float, float] = (0.8, 1.2)  # [P] (1 ± 0.2) x nominal, every body
    kp_offset: tuple[float, float] = (-20.0, 20.0)  # [P] actuator Kp offset in [-20, 20] ...
    kp_reference: float = 65.0                    # ... of the legs' servo gain; others scale alike
    foot_contact_offset_m: tuple[float, float, float] = (0.006, 0.003, 0.003)  # [P] (±x, ±y, ±z)
    com_offset_m: float = 0.015                   # [P] COM translation ±0.015 m (xyz)
    backlash_deg: tuple[float, float] = (0.0, 1.0)  # ASSUMED: play of each mechanism per episode
    # ASSUMED: constraint stiffness (solref time constant; 1 = 2 dt, MuJoCo's stiffest stable), a
    # narrow range because the backlash play grows with its square (mechanisms/backlash.py;
    # measured: docs/training.md, "Settings")
    constraint_timeconst_scale: tuple[float, float] = (1.0, 1.25)
    terrain_height_m: tuple[float, float] = (0.0, 0.02)  # [P] height map Δh in [0, 0.02] m
    terrain_shift_m: float = 2.0                  # ASSUMED: patch of the 8 m x 8 m field, ±x, ±y
    # ours (paper: the model's floor in every episode): a share of episodes on a foot-floor contact
    # drawn from hard and slippery to soft and sinking (each parameter uniform; MuJoCo's terms, see
    # evaluation/surfaces.py); 0 = the paper. ASSUMED ranges, spanning the evaluation's surfaces
    floor_probability: float = 0.0
    floor_friction: tuple[float, float] = (0.4, 1.2)          # sliding
    floor_torsional: tuple[float, float] = (0.005, 0.05)      # torsional friction (grass pile: high)
    floor_rolling: tuple[float, float] = (0.0001, 0.005)
    floor_timeconst_s: tuple[float, float] = (0.006, 0.05)    # solref time constant: hard .. soft
    floor_dampratio: tuple[float, float] = (0.6, 1.5)         # bouncing .. absorbing
    floor_width_m: tuple[float, float] = (0.0005, 0.015)      # solimp width: how far a foot sinks
    floor_d0: tuple[float, float] = (0.8, 0.95)               # solimp d0 (dwidth 0.95, midpoint 0.5, power 2)

    def __post_init__(self) -> None:
        if not 0.0 <= self.floor_probability <= 1.0:
            raise ValueError(f"randomization.floor_probability must be in [0, 1], got {self.floor_probability}")
        if self.floor_timeconst_s[0] < 0.004:
            raise ValueError(f"randomization.floor_timeconst_s starts at {self.floor_timeconst_s[0]} s, below 2 physics "
                             f"steps (0.004 s), where MuJoCo silently stiffens the contact: raise it to >= 0.004")
        for name in ("floor_friction", "floor_torsional", "floor_rolling", "floor_timeconst_s", "floor_dampratio",
                     "floor_width_m", "floor_d0"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"randomization.{name} must be a range 0 < lo <= hi, got ({lo}, {hi})")


@dataclasses.dataclass(frozen=True)
class Disturbances:
    """[P] "Disturbances".

    The IMU displacement moves the simulated accelerometer off the base site (a rigid-body
    effect, alpha x r + omega x (omega x r)); the gyro and the orientation of a rigid IMU do not
    change with it. It reaches the policy only through a projected gravity estimated from the
    accelerometer: with ``EnvConfig.gravity_estimate="madgwick"`` (the robot's filter); the paper's
    ``"exact"`` observation reads no accelerometer, so there it draws but cannot act.
    """

    obs_noise: float = 0.03                       # [P] ±0.03 on IMU and joint readings (uniform)
    kick_interval_steps: int = 50                 # [P] kicks every 50 steps ...
    kick_speed_mps: tuple[float, float] = (0.2, 0.45)   # [P] ... of 0.2-0.45 m/s
    small_kick_interval_steps: int = 10           # [P] small kicks every 10 steps ...
    small_kick_speed_mps: tuple[float, float] = (0.05, 0.1)  # [P] ... of 0.05-0.1 m/s
    imu_tilt_rad: float = 0.06                    # [P] IMU tilt ±0.06 rad
    imu_displacement_m: float = 0.006             # [P] IMU displacement ±0.006 m (xyz)
    kicks: bool = True
    small_kicks: bool = True
    # Ours, not the paper's (0, 0: off): a push curriculum per environment, after Rudin et al.'s
    # terrain levels (CoRL 2021). Each large kick that comes due finds the robot up since the last
    # one and raises that environment's kick scale by ``kick_level_up``; a fall lowers it by
    # ``kick_level_down``; the scale stays in [0, 1] and a new episode keeps it. Where on, it
    # replaces the stage's global push curriculum (``StageGoal.kick_scale_*``) in training; a
    # trained policy's robot never has it.
    kick_level_up: float = 0.0
    kick_level_down: float = 0.0

    def __post_init__(self) -> None:
        if self.kick_level_up < 0 or self.kick_level_down < 0 or (self.kick_level_up > 0) != (self.kick_level_down > 0):
            raise ValueError(f"disturbances.kick_level_up and kick_level_down must both be > 0 (a push curriculum "
                             f"per environment) or both 0 (off), got {self.kick_level_up}, {self.kick_level_down}")

    @property
    def kick_levels(self) -> bool:
        """Whether each environment keeps its own kick level (``kick_level_up`` > 0, large kicks on)."""
        return self.kick_level_up > 0 and self.kicks


@dataclasses.dataclass(frozen=True)
class Latency:
    """[P] "Latency"."""

    obs_delay_std_s: float = 0.010                # [P] N(0, 10^2 ms^2) on the 20 ms step
    max_action_delay_steps: int = 2               # [P] Uniform{0, 1, 2} steps (0-40 ms)


@dataclasses.dataclass(frozen=True)
class Filters:
    """Second-order Butterworth low-pass and deadband on actions and observations (§IV-D).

    The observation filters act on the sensor part of a frame (yaw rate, projected gravity,
    ``q - q_nom``), before the delay; the command and the last action pass unfiltered. The paper
    gives no cutoffs or widths: a cutoff of ``None`` or a width of 0 turns a filter off.
    """

    action_cutoff_hz: float | None = 10.0         # ASSUMED
    action_deadband_rad: float = 0.0              # ASSUMED: off unless set
    obs_cutoff_hz: float | None = None            # ASSUMED: off unless set (below 25 Hz Nyquist)
    obs_deadband: float = 0.0                     # ASSUMED: off unless set


@dataclasses.dataclass(frozen=True)
class RewardScales:
    """Weights of the thirteen terms of [R] and the balancing stages' ``capture_point`` (ASSUMED values;
    the paper gives the forms only).

    The terms carry the table's signs (penalties are negative), so every weight is positive.
    """

    tracking_lin_vel: float = 1.0
    tracking_ang_vel: float = 0.5
    lin_vel_z: float = 2.0
    ang_vel_xy: float = 0.05
    orientation: float = 5.0
    torques: float = 2e-4
    action_rate: float = 0.01
    action_magnitude: float = 0.005
    feet_air_time: float = 2.0
    foot_slip: float = 0.1
    feet_phase: float = 1.0
    stand_still: float = 0.5
    termination: float = 1.0
    capture_point: float = 0.0                    # not in [R]; the stages before walking set it
    swing_load: float = 0.0                       # not in [R]: the load on the foot the clock swings (rewards.py)
    foot_placement: float = 0.0                   # not in [R]: touchdowns where the capture point asks (rewards.py)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if getattr(self, f.name) < 0:
                raise ValueError(f"reward_scales.{f.name} must be >= 0 (the term carries its sign), "
                                 f"got {getattr(self, f.name)}")


@dataclasses.dataclass(frozen=True)
class RewardShape:
    tracking_sigma: float = 0.25
    feet_phase_sigma: float = 0.01
    air_time_threshold_s: float = 0.2
    cmd_epsilon: float = 0.05
    swing_height_m: float = 0.035                 # BRUCE's stock swing apex (bruce-facts)
    gait_frequency_hz: float = 1.9                # the paper's stepping frequency (§V-B)
    capture_point_sigma_m: float = 0.02           # ASSUMED: near the settled CoM's 26 mm margin to the sole's end
    # not in the paper (0 = off): > 0 pays the capture-point term also while a large kick allows
    # steps (gait.push_hold_s), with this sigma, m: a push moves the capture point v / omega_0 off
    # the feet (57 mm for 0.3 m/s), where sigma 0.02 pays exp(-4); a step under it pays again
    capture_point_pushed_sigma_m: float = 0.0
    # not in the paper (0 = its instantaneous velocity): the tracking terms compare the command with
    # the base velocity low-passed over this time constant, s (rewards.low_pass), so the sideways
    # sway of a stepping gait, at half the step frequency, is not scored as a velocity error
    tracking_filter_s: float = 0.0
    # the foot_placement term's sigma, m (ASSUMED): a 0.38 m/s push moves the capture point 72 mm
    # ahead of the feet, where 0.04 pays exp(-1.6) for a foot set down in place
    foot_placement_sigma_m: float = 0.04

    def __post_init__(self) -> None:
        if not self.foot_placement_sigma_m > 0:
            raise ValueError(f"reward_shape.foot_placement_sigma_m must be > 0 m, got {self.foot_placement_sigma_m}")
        if not self.capture_point_pushed_sigma_m >= 0:
            raise ValueError(f"reward_shape.capture_point_pushed_sigma_m must be >= 0 m (0: the term is off while "
                             f"pushed), got {self.capture_point_pushed_sigma_m}")
        if not self.tracking_filter_s >= 0:
            raise ValueError(f"reward_shape.tracking_filter_s must be >= 0 s (0: the instantaneous velocity), "
                             f"got {self.tracking_filter_s}")


@dataclasses.dataclass(frozen=True)
class Commands:
    vx_mps: tuple[float, float] = (-0.1, 0.2)      # ASSUMED around the paper's 0.18 m/s peak
    vy_mps: tuple[float, float] = (-0.1, 0.1)
    yaw_rate: tuple[float, float] = (-0.5, 0.5)
    resample_steps: int = 250                     # ASSUMED: new command every 5 s
    zero_probability: float = 0.2                 # ASSUMED: share of standing commands
    # not in the paper: the share of the zero commands that order stepping in place (the gait clock
    # runs at zero velocity: gait.py); 0 = the paper's commands
    step_probability: float = 0.0
    # not in the paper: the box a command curriculum starts from (``EnvState.command_scale`` 0; each
    # bound moves linearly to the ranges above at 1, where the paper's stages stay). Forward only:
    # with every command mixed in from the start the policy learnt to fall at 0.2 m/s, with these
    # it walked (measured: docs/training.md, G5 and G7)
    start_vx_mps: tuple[float, float] = (0.15, 0.25)
    start_vy_mps: tuple[float, float] = (0.0, 0.0)
    start_yaw_rate: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not 0.0 <= self.step_probability <= 1.0:
            raise ValueError(f"commands.step_probability must be in [0, 1], got {self.step_probability}")
        for name in ("vx_mps", "vy_mps", "yaw_rate", "start_vx_mps", "start_vy_mps", "start_yaw_rate"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"commands.{name} must be [low, high] with low <= high, got [{lo}, {hi}]")

    def ranges(self, scale):
        """``(lo, hi)`` [vx, vy, yaw rate] of the commands at curriculum scale ``scale`` (1: the
        ranges, 0: the start box), as arrays of ``scale``'s library (numpy or jax.numpy)."""
        full = (self.vx_mps, self.vy_mps, self.yaw_rate)
        start = (self.start_vx_mps, self.start_vy_mps, self.start_yaw_rate)
        lo = [(1.0 - scale) * s[0] + scale * f[0] for s, f in zip(start, full)]
        hi = [(1.0 - scale) * s[1] + scale * f[1] for s, f in zip(start, full)]
        return lo, hi


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The robot the environment simulates (``model.BuildOptions``; its floor is ``EnvConfig.terrain``,
    which the stages switch). Every policy's metadata and ONNX file record it. The play of each
    episode's mechanisms is ``Randomization.backlash_deg``; the built model has none."""

    # closed chains: all (the paper's robot), none (the serial "simplified" robot, ideal mappings),
    # or a comma list of differential, five_bar, four_bar
    mechanisms: str = "all"
    four_bar: str = "loop"                        # loop (point constraint) | poly (polynomial coupling, eq. 6)
    five_bar: str = "loop"                        # loop (eq. 4) | poly (polynomial tendon coupling)
    # the BEAR joints' friction loss (model.BuildOptions.joint_friction; ASSUMED from the public
    # model, which does not apply it): off is 7-12 % cheaper physics (docs/benchmarks.md)
    joint_friction: bool = True
    # training wheels (model.BuildOptions.sole_extension_m, m at toe and heel; not the robot's): 0 = BRUCE's sole
    sole_extension_m: float = 0.0

    def __post_init__(self) -> None:
        self.build_options("flat")                # the model layer checks the names

    def build_options(self, terrain: str):
        from bruce_rl.model import BuildOptions

        return BuildOptions(mechanisms=self.mechanisms, four_bar=self.four_bar, five_bar=self.five_bar,
                            terrain=terrain, joint_friction=self.joint_friction,
                            sole_extension_m=self.sole_extension_m)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    control_dt_s: float = 0.02                    # policy at 50 Hz (§V-B)
    substeps: int = 10                            # 10 x 2 ms physics steps
    episode_steps: int = 1000                     # 20 s
    history: int = 5                              # H of eq. (obs), ASSUMED
    # eq. (obs) observes the yaw rate only; "xyz" observes the IMU's roll and pitch rates too (not
    # in the paper; measured to matter for balancing under kicks: docs/training.md)
    gyro: str = "yaw"                             # yaw | xyz
    # the gait clock (sin, cos of the phase feet_phase follows) in the observation: not in eq. (obs),
    # where the policy cannot see the clock the feet-phase reward [R] follows (docs/training.md)
    gait_clock: bool = False
    # ours, 0 = none (the paper has no clock): the command x the clock's first K harmonics in the
    # observation (observation.clock_command), so a stride scaled by the command is linear in the
    # policy's input. Needs gait_clock.
    clock_command: int = 0
    # stepping allowed after a large kick (gait.py); the default is the paper's gates
    gait: Gait = Gait()
    # a stepping reference added to the motor targets while the command moves (env/gait_reference.py;
    # not in the paper): the policy learns the residual. Needs gait_clock, to see the phase it follows.
    gait_reference: bool = False
    # ASSUMED: the reference's amplitude ramps over this time when the command starts or stops moving,
    # because switched on at once it tips the robot over (docs/training.md, "A gait reference")
    gait_reference_ramp_s: float = 0.5
    # the policy's projected gravity (eq. projected_g): "exact" from the tilted IMU's orientation in
    # the simulator (the paper's: §IV-B names the Madgwick filter "on hardware"), which no accelerometer
    # enters, so the IMU displacement cannot act; "madgwick" (not the paper's in training) from the
    # robot's filter of gyro and the tilted, displaced accelerometer (docs/training.md, measured)
    gravity_estimate: str = "exact"
    # ASSUMED: the filter's gain, the deployment runtime's default (deploy/export.py DEFAULT_BETA)
    madgwick_beta: float = 0.05
    # a training aid (not the paper; 0 = off): after each control step the base's velocity along
    # its heading moves this fraction of the way to the commanded vx (a propelling assistant after
    # Yu, Turk & Liu 2018, "Learning symmetric and low-energy locomotion"). Never on a trained
    # policy's robot (policy/trained.py); the training probe reads the policy without it
    assist_gain: float = 0.0
    action_scale: float = 0.5                     # q_t = q_nom + scale * a_t, ASSUMED
    action_space: str = "position"                # position | residual | residual_previous (§IV-B)
    min_base_height_m: float = 0.2                # a fall ends the episode (ASSUMED)
    max_tilt_rad: float = 1.0
    terrain: str = "flat"                         # flat | rough: the model's floor this stage needs
    model: ModelConfig = ModelConfig()
    randomization: Randomization = Randomization()
    disturbances: Disturbances = Disturbances()
    latency: Latency = Latency()
    filters: Filters = Filters()
    reward_scales: RewardScales = RewardScales()
    reward_shape: RewardShape = RewardShape()
    commands: Commands = Commands()
    # ours (the paper: 0, every episode starts at rest in the standing keyframe): this share of
    # the training episodes starts instead at a state drawn from ``start_states``, an .npz of the
    # sampling oracle's recoveries from standstill pushes (``bruce-rl recovery-starts``,
    # control/sampling.py): exploration that begins where a recovering step is under way
    # (Salimans & Chen 2018 start from a demonstration's states). Only the start state: no
    # reference enters the actions or the rewards. ``LocomotionEnv.start`` (evaluation) never does.
    start_states: str = ""
    start_state_probability: float = 0.0

    def without_training_aids(self) -> "EnvConfig":
        """This environment without the aids that only training has: the propelling assistant
        (``assist_gain``), the start states, the per-environment kick levels and the trigger's
        teacher; the stage's kicks, randomisation and robot stay."""
        return dataclasses.replace(
            self, assist_gain=0.0, start_states="", start_state_probability=0.0,
            gait=dataclasses.replace(self.gait, trigger_teacher=0.0),
            disturbances=dataclasses.replace(self.disturbances, kick_level_up=0.0, kick_level_down=0.0))

    def __post_init__(self) -> None:
        if not 0.0 <= self.start_state_probability <= 1.0:
            raise ValueError(f"start_state_probability must be in [0, 1], got {self.start_state_probability}")
        if self.start_state_probability > 0 and not self.start_states:
            raise ValueError("start_state_probability > 0 needs start_states: the .npz that bruce-rl "
                             "recovery-starts writes (set env.start_states=PATH)")
        if self.start_state_probability > 0 and self.action_space != "position":
            raise ValueError(f"start_states give the oracle's motor targets as the first actions of "
                             f"action_space=position, not {self.action_space!r}: use position")
        if self.action_space not in ("position", "residual", "residual_previous"):
            raise ValueError(f"action_space must be position, residual or residual_previous, got {self.action_space!r}")
        if not 0.0 <= self.assist_gain <= 1.0:
            raise ValueError(f"assist_gain must be in [0, 1] (the share of the vx error removed per control step; "
                             f"0 = no assistant), got {self.assist_gain}")
        if self.history < 1:
            raise ValueError(f"history must be >= 1, got {self.history}")
        if self.terrain not in ("flat", "rough"):
            raise ValueError(f"terrain must be flat or rough, got {self.terrain!r}")
        if self.gyro not in GYRO:
            raise ValueError(f"gyro must be yaw (the paper's observation) or xyz (all three IMU rates), got {self.gyro!r}")
        if not isinstance(self.gait_clock, bool):
            raise ValueError(f"gait_clock must be true or false, got {self.gait_clock!r}")
        if not isinstance(self.clock_command, int) or self.clock_command < 0 or \
                (self.clock_command and not self.gait_clock):
            raise ValueError(f"clock_command must be an integer >= 0 (harmonics of the command x clock products), "
                             f"> 0 only with gait_clock=true; got {self.clock_command!r}")
        if not isinstance(self.gait_reference, bool):
            raise ValueError(f"gait_reference must be true or false, got {self.gait_reference!r}")
        if self.gait_reference and not self.gait_clock:
            raise ValueError("gait_reference=true needs gait_clock=true: the policy must observe the phase "
                             "the reference follows (set both)")
        if self.commands.step_probability > 0 and not self.gait_clock:
            raise ValueError("commands.step_probability > 0 needs gait_clock=true: the policy sees an order to step "
                             "in place only through its clock (set env.gait_clock=true)")
        if self.gait.trigger and not self.gait_clock:
            raise ValueError("gait.trigger_hold_s > 0 needs gait_clock=true: the trigger runs the clock the policy "
                             "observes (set env.gait_clock=true)")
        if self.gait_reference_ramp_s < 0:
            raise ValueError(f"gait_reference_ramp_s must be >= 0, got {self.gait_reference_ramp_s}")
        if self.gait_reference and self.action_space != "position":
            raise ValueError(f"gait_reference adds to the nominal targets of action_space=position, not to "
                             f"{self.action_space!r} (whose targets would accumulate it): use position")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if self.gravity_estimate not in ("madgwick", "exact"):
            raise ValueError(f"gravity_estimate must be madgwick (the robot's filter) or exact (the IMU's true "
                             f"orientation), got {self.gravity_estimate!r}")
        if not self.madgwick_beta >= 0:
            raise ValueError(f"madgwick_beta must be >= 0, got {self.madgwick_beta}")


def _stage_configs() -> dict[str, EnvConfig]:
    """The environment of each curriculum stage (§IV-E), in order, each a complete configuration.

    * ``stand``: keep upright, no commands, no kicks (all stages keep the randomisation);
    * ``kicks``: balance under the small kicks (every 10 steps, 0.05-0.1 m/s);
    * ``terrain``: all kicks, the full randomisation on uneven ground (a height field redrawn per
      episode; the model must be built with ``terrain="rough"``);
    * ``walk``: walking on random velocity commands with every disturbance.

    Beyond the paper, every stage (``_STEPPING``, each a flag away, docs/training.md "An
    end-to-end policy"): all three gyro rates, the gait clock in the observation, stepping allowed
    for 0.6 s after a large kick (``gait.py``), the ``swing_load`` term, feet-phase sigma 0.02;
    in every stage, orders to step in place (half the zero commands); in the kicks
    stage, large kicks of 0.1-0.3 m/s at a third of the paper's rate; on rough ground, half the
    episodes on a random foot-floor contact (``Randomization.floor_probability``).
    training/curriculum.py pairs each with the goal that ends it.
    """
    base = EnvConfig(**_STEPPING)
    shape = dataclasses.replace(base.reward_shape, feet_phase_sigma=0.02)
    standing = dataclasses.replace(base.commands, zero_probability=1.0)
    stepping = dataclasses.replace(standing, step_probability=0.5)
    # §IV-E: the balancing stages reward the CoM over the feet and little sway (ASSUMED weight).
    # ours: swing load 5 and feet phase 3 unloaded the swinging foot faster than 2 and 1 (measured:
    # docs/training.md, "An end-to-end policy")
    balance = dataclasses.replace(base.reward_scales, capture_point=2.0, swing_load=5.0, feet_phase=3.0)
    walking = dataclasses.replace(base.reward_scales, swing_load=5.0, feet_phase=3.0)
    d = base.disturbances
    # ours: half the rough-ground episodes on a random foot-floor contact (soft, sinking, slippery)
    floors = dataclasses.replace(base.randomization, floor_probability=0.5)
    return {
        # ours: stepping in place is ordered from the first stage on, where the policy learns it on
        # flat ground without kicks (docs/training.md, "An end-to-end policy")
        "stand": dataclasses.replace(base, commands=stepping, reward_scales=balance, reward_shape=shape,
                                     disturbances=dataclasses.replace(d, kicks=False, small_kicks=False)),
        # ours: large kicks too, every 150 steps and of 0.1-0.3 m/s (about what the ankles absorb:
        # docs/training.md), so that stepping begins to pay before the terrain stage's paper kicks
        "kicks": dataclasses.replace(base, commands=stepping, reward_scales=balance, reward_shape=shape,
                                     disturbances=dataclasses.replace(d, kicks=True, small_kicks=True,
                                                                      kick_interval_steps=150,
                                                                      kick_speed_mps=(0.1, 0.3))),
        "terrain": dataclasses.replace(base, commands=stepping, terrain="rough", reward_scales=balance,
                                       reward_shape=shape, randomization=floors),
        # ASSUMED sigma: the default 0.25 pays standing still at a walking command nearly the whole
        # tracking reward (docs/training.md, "Settings"); the balancing stages keep 0.25
        # ours: the command x clock products (2 harmonics): without them the policy kept its
        # episodes a quarter as often while learning to walk (measured: docs/training.md, G7/G8)
        "walk": dataclasses.replace(base, terrain="rough", reward_scales=walking, randomization=floors,
                                    commands=dataclasses.replace(base.commands, zero_probability=0.3,
                                                                 step_probability=0.5),
                                    reward_shape=dataclasses.replace(shape, tracking_sigma=0.1), clock_command=2),
    }


#: What every stage sets beyond EnvConfig's paper defaults (each undone by one --set env.KEY=VALUE).
_STEPPING = {"gyro": "xyz", "gait_clock": True, "gait": Gait(push_hold_s=0.6)}


_STAGES = _stage_configs()   # frozen, so one instance each serves every caller
STAGES = tuple(_STAGES)


def paper_stage(name: str) -> EnvConfig:
    """The stage ``name`` as the paper has it: every addition of ``_stage_configs`` undone (the
    paper's observation (no clock, no command x clock), no orders to step in place, no push
    allowance, no swing load, the feet-phase defaults, the paper's kicks per stage); the balancing
    stages' capture point stays. The goals' curriculums (push, command) are
    ``training/curriculum.py``'s: ``--set walk.command_scale_start=1`` etc."""
    cfg, base = stage(name), EnvConfig()
    d = dataclasses.replace(cfg.disturbances, kicks=name in ("terrain", "walk"),
                            kick_interval_steps=base.disturbances.kick_interval_steps,
                            kick_speed_mps=base.disturbances.kick_speed_mps)
    return dataclasses.replace(
        cfg, gyro=base.gyro, gait_clock=base.gait_clock, clock_command=base.clock_command, gait=base.gait, disturbances=d,
        randomization=dataclasses.replace(cfg.randomization, floor_probability=0.0),
        commands=dataclasses.replace(cfg.commands, step_probability=0.0),
        reward_scales=dataclasses.replace(cfg.reward_scales, swing_load=0.0, feet_phase=base.reward_scales.feet_phase),
        reward_shape=dataclasses.replace(cfg.reward_shape, feet_phase_sigma=base.reward_shape.feet_phase_sigma))


def stage(name: str) -> EnvConfig:
    """The environment of the curriculum stage ``name`` (one of ``STAGES``)."""
    if name not in _STAGES:
        raise ValueError(f"unknown stage {name!r}: choose from {', '.join(STAGES)}")
    return _STAGES[name]
