"""Deployment: ONNX export vs the JAX policy, refusal of mismatched files, the Madgwick filter against
the simulator's ground truth, gravity sign conventions, and the runtime standing the simulated robot.

Policies are built programmatically (Brax networks, random weights, a non-trivial normaliser), so
no training is needed; small N and T keep the whole file well under a minute on 2 cores.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.files import UserError

ACT = 16


def make_policy(path, hidden=(32, 32), distribution="normal", seed=0, normalizer_spread=True, out_gain=1.0,
                out_bias=None, gyro="yaw", gait_clock=False, gait_reference=False, edit=None, clock_command=0,
                trigger_hold_s=0.0):
    """A policy folder as training writes it (``save_policy``), without training. ``out_bias``:
    added to the output layer's bias (a constant action); ``edit(params)``: sets the parameters by hand."""
    from bruce_rl.env import observation
    from bruce_rl.env.config import paper_stage
    from bruce_rl.env.locomotion import PRIVILEGED_SIZE
    from bruce_rl.model import ACTUATORS
    from bruce_rl.training.checkpoint import save_policy
    from bruce_rl.config_io import to_dict
    from bruce_rl.training.config import PPOConfig
    from bruce_rl.training.ppo import fresh_policy_tree, make_networks

    cfg = PPOConfig(policy_hidden=hidden, distribution=distribution)
    from bruce_rl.env.gait import Gait

    env_cfg = dataclasses.replace(paper_stage("stand"), gyro=gyro, gait_clock=gait_clock, gait_reference=gait_reference,
                                  clock_command=clock_command, gait=Gait(trigger_hold_s=trigger_hold_s))
    n = env_cfg.history * observation.Layout(gyro, gait_clock, clock_command).size
    n_act = ACT + int(trigger_hold_s > 0)
    net = make_networks(cfg, n, PRIVILEGED_SIZE, n_act)
    tree = fresh_policy_tree(net, n, PRIVILEGED_SIZE)
    params = net.policy_network.init(jax.random.PRNGKey(seed))
    if out_gain != 1.0:  # make actions O(1), so a 1e-5 agreement means something
        params = jax.tree_util.tree_map_with_path(
            lambda p, x: x * out_gain if "Dense_0" in jax.tree_util.keystr(p) else x, params)
    if out_bias is not None:
        params["params"]["Dense_0"]["bias"] = params["params"]["Dense_0"]["bias"] + jnp.asarray(out_bias, jnp.float32)
    if edit is not None:
        params = edit(params)
    norm = tree["normalizer"]
    if normalizer_spread:
        rng = np.random.default_rng(seed)
        norm = norm.replace(mean={**norm.mean, "state": jnp.asarray(rng.normal(0, 0.5, n), jnp.float32)},
                            std={**norm.std, "state": jnp.asarray(rng.uniform(0.05, 2.0, n), jnp.float32)})
    meta = {"ppo": to_dict(cfg), "env": to_dict(env_cfg), "stage": "stand", "observation_size": n,
            "privileged_size": PRIVILEGED_SIZE, "action_size": n_act, "actuators": list(ACTUATORS),
            "provenance": {"command": "tests/test_deploy.py"}}
    save_policy(path, norm, params, meta)
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from bruce_rl.deploy.export import export

    d = tmp_path_factory.mktemp("deploy")
    folder = make_policy(d / "policy", out_gain=5.0)
    summary = export(folder, d / "policy.onnx")
    return folder, d / "policy.onnx", summary


def _jax_actions(folder, obs):
    from bruce_rl.training import checkpoint, ppo

    network, params, _ = checkpoint.load_policy(folder)
    return np.asarray(ppo.deterministic_policy(network, params)(jnp.asarray(obs)))


def test_onnx_and_numpy_match_the_jax_policy(exported):
    from bruce_rl.deploy.policy import NumpyPolicy, OnnxPolicy

    folder, path, summary = exported
    onnx_pol, np_pol = OnnxPolicy(path), NumpyPolicy(path)
    n = onnx_pol.config.observation_size
    obs = np.random.default_rng(7).normal(0, 2.0, (64, n)).astype(np.float32)
    want = _jax_actions(folder, obs)
    assert want.shape == (64, ACT) and np.std(want) > 0.3        # O(1) actions: the check is not vacuous
    np.testing.assert_allclose(onnx_pol(obs), want, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np_pol(obs), want, atol=1e-5, rtol=0)
    np.testing.assert_allclose(onnx_pol(obs[3]), want[3], atol=1e-5, rtol=0)   # one observation, no batch
    assert summary["max_abs_error_vs_jax"] <= 1e-5


def test_tanh_normal_policy_exports_its_mode(tmp_path):
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import OnnxPolicy

    folder = make_policy(tmp_path / "p", hidden=(16,), distribution="tanh_normal", seed=3)
    export(folder, tmp_path / "p.onnx")
    obs = np.random.default_rng(1).normal(0, 2.0, (16, OnnxPolicy(tmp_path / "p.onnx").config.observation_size))
    obs = obs.astype(np.float32)
    got = OnnxPolicy(tmp_path / "p.onnx")(obs)
    np.testing.assert_allclose(got, _jax_actions(folder, obs), atol=1e-5, rtol=0)
    assert np.all(np.abs(got) <= 1.0 + 1e-6) and np.std(got) > 0.3      # squashed, and not all zero


def test_metadata_describes_the_training_setup(exported):
    import onnx

    from bruce_rl.env.config import paper_stage
    from bruce_rl.model import ACTUATORS, build

    _, path, _ = exported
    meta = {p.key: json.loads(p.value) for p in onnx.load(str(path)).metadata_props}
    cfg = paper_stage("stand")
    assert meta["observation"]["history"] == cfg.history == 5
    assert meta["observation"]["size"] == 5 * (1 + 3 + 3 + 16 + 16)
    assert meta["action"]["scale"] == cfg.action_scale
    np.testing.assert_allclose(meta["action"]["q_nom"], build().q_nom, atol=1e-7)
    assert meta["actuators"] == list(ACTUATORS) and meta["actuators"][0] == "hip_yaw_r"
    assert meta["rates"]["control_hz"] == pytest.approx(50.0)
    # the robot it was trained on, and the filter gain it was trained with
    assert meta["model"] == {"mechanisms": "all", "four_bar": "loop", "five_bar": "loop", "joint_friction": True,
                             "sole_extension_m": 0.0, "terrain": "flat"}
    assert meta["madgwick"]["beta"] == cfg.madgwick_beta
    assert (meta["termination"]["min_base_height_m"], meta["termination"]["max_tilt_rad"]) == (
        cfg.min_base_height_m, cfg.max_tilt_rad)
    assert meta["filters"]["action"]["cutoff_hz"] == cfg.filters.action_cutoff_hz
    # 10 Hz 2nd-order Butterworth at 50 Hz: unit gain at DC, as a low-pass must have
    b, a = meta["filters"]["action"]["b"], meta["filters"]["action"]["a"]
    assert sum(b) / sum(a) == pytest.approx(1.0)


def test_an_all_rates_gyro_policy_exports_and_the_runtime_observes_the_three_rates(tmp_path):
    """``env.gyro=xyz``: the frame starts with the IMU's roll, pitch and yaw rates (41 entries, not
    39); the export records that layout and the runtime builds it from a raw reading."""
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import OnnxPolicy
    from bruce_rl.deploy.robot import SensorReading
    from bruce_rl.deploy.runtime import PolicyRuntime
    from bruce_rl.model import build

    out = export(make_policy(tmp_path / "p", gyro="xyz"), tmp_path / "p.onnx")
    policy = OnnxPolicy(out["output"])
    cfg = policy.config
    assert cfg.layout[0] == ("gyro", 3) and cfg.frame_size == 41 and cfg.observation_size == 5 * 41
    q = build().q_nom
    ctl = PolicyRuntime(policy, cfg)
    ctl.reset(SensorReading(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), q))
    obs = ctl.observe(SensorReading(0.02, np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.0, 9.81]), q + 0.01))
    assert obs.shape == (205,)
    np.testing.assert_allclose(obs[:3], [0.1, -0.2, 0.3], atol=1e-6)     # no observation filter by default
    np.testing.assert_allclose(obs[3:6], [0.0, 0.0, -1.0], atol=1e-6)    # upright: gravity straight down
    np.testing.assert_allclose(obs[9:25], 0.01, atol=1e-6)               # q - q_nom
    np.testing.assert_allclose(obs[41:44], 0.0, atol=1e-6)               # the reset's frame behind it
    assert policy(obs).shape == (16,)


def test_a_gait_clock_policy_exports_its_frequency_and_the_runtime_keeps_the_clock(tmp_path):
    """``env.gait_clock``: the metadata gives the clock's frequency (the gait's, 1.9 Hz) and the
    runtime's frame holds (sin, cos) of 2 pi f dt k after k ticks, as the environment's does."""
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import OnnxPolicy
    from bruce_rl.deploy.robot import SensorReading
    from bruce_rl.deploy.runtime import PolicyRuntime
    from bruce_rl.model import build

    policy = OnnxPolicy(export(make_policy(tmp_path / "p", gyro="xyz", gait_clock=True), tmp_path / "p.onnx")["output"])
    cfg = policy.config
    assert cfg.gait_clock_hz == pytest.approx(1.9) and cfg.gait_clock_cmd_epsilon == pytest.approx(0.05)
    assert ("gait_clock", 2) in cfg.layout and cfg.frame_size == 43
    q = build().q_nom
    ctl = PolicyRuntime(policy, cfg, command=(0.15, 0.0, 0.0))
    reading = SensorReading(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), q)
    ctl.reset(reading)
    for k in range(1, 6):
        obs = ctl.observe(reading)
        w = 2 * np.pi * 1.9 * 0.02 * k
        np.testing.assert_allclose(obs[9:11], [np.sin(w), np.cos(w)], atol=1e-6)
    assert policy(obs).shape == (16,)
    ctl.command = np.zeros(3, np.float32)   # standing: the clock held at phase pi
    np.testing.assert_allclose(ctl.observe(reading)[9:11], [0.0, -1.0], atol=1e-6)
    ctl.step_in_place = True                # ordered to step in place: it runs on, as in LocomotionEnv
    w = 2 * np.pi * 1.9 * 0.02 * 7
    np.testing.assert_allclose(ctl.observe(reading)[9:11], [np.sin(w), np.cos(w)], atol=1e-6)
    # a policy not trained on such orders is refused them
    assert not cfg.step_in_place
    from bruce_rl.deploy.sim_eval import sim_survival

    with pytest.raises(UserError, match="step in place"):
        sim_survival(tmp_path / "p.onnx", 1, 0.1, step_in_place=True)
    # metadata claiming a clock without its frequency is refused
    bad = _edit_observation_metadata(tmp_path / "p.onnx", tmp_path / "bad.onnx", lambda d: d.pop("gait_clock_hz"))
    with pytest.raises(UserError, match="gait_clock_hz"):
        OnnxPolicy(bad)


def test_a_gait_trigger_policy_exports_its_hold_and_the_runtime_runs_the_clock_on_it(tmp_path):
    """``env.gait.trigger_hold_s``: the network gives the motors' 16 actions and the trigger; a
    positive trigger runs the runtime's clock for the hold (0.1 s: 5 ticks at 50 Hz), as
    ``LocomotionEnv.step`` does, and the motors get only their own 16 entries."""
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import OnnxPolicy
    from bruce_rl.deploy.robot import SensorReading
    from bruce_rl.deploy.runtime import PolicyRuntime
    from bruce_rl.model import build

    path = export(make_policy(tmp_path / "p", gyro="xyz", gait_clock=True, trigger_hold_s=0.1),
                  tmp_path / "p.onnx")["output"]
    policy = OnnxPolicy(path)
    cfg = policy.config
    assert (cfg.action_size, cfg.motors, cfg.gait_trigger_hold_s) == (17, 16, pytest.approx(0.1))
    assert policy(np.zeros(cfg.observation_size, np.float32)).shape == (17,)
    q = build().q_nom
    ctl = PolicyRuntime(policy, cfg)
    reading = SensorReading(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), q)
    ctl.reset(reading)
    shown = []
    for k in range(1, 10):
        obs = ctl.observe(reading)
        shown.append(not np.allclose(obs[9:11], [0.0, -1.0], atol=1e-6))
        trigger = 1.0 if k == 2 else -1.0
        target = ctl.act(np.r_[np.zeros(16), trigger], q)
        assert target.shape == (16,) and ctl.last_action.shape == (16,)
    # triggered after tick 2's observation: the clock shows in the next 5 observations (ticks 3-7)
    assert shown == [False, False, True, True, True, True, True, False, False]
    w = 2 * np.pi * 1.9 * 0.02 * 3
    ctl.reset(reading)
    ctl.observe(reading), ctl.observe(reading)
    ctl.act(np.r_[np.zeros(16), 1.0], q)
    np.testing.assert_allclose(ctl.observe(reading)[9:11], [np.sin(w), np.cos(w)], atol=1e-6)


def test_a_command_clock_policy_exports_and_the_runtime_observes_the_products(tmp_path):
    """``env.clock_command=2``: the exported layout has the 12 products after the clock, and the
    runtime's frame holds vx cos(k w), vx sin(k w) (k = 1, 2) at the clock's phase w, the other
    commands' products 0, and its ONNX graph reads the longer observation."""
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import OnnxPolicy
    from bruce_rl.deploy.robot import SensorReading
    from bruce_rl.deploy.runtime import PolicyRuntime
    from bruce_rl.model import build

    policy = OnnxPolicy(export(make_policy(tmp_path / "p", gyro="xyz", gait_clock=True, clock_command=2),
                               tmp_path / "p.onnx")["output"])
    cfg = policy.config
    assert ("clock_command", 12) in cfg.layout and cfg.frame_size == 55
    ctl = PolicyRuntime(policy, cfg, command=(0.15, 0.0, 0.0))
    reading = SensorReading(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), build().q_nom)
    ctl.reset(reading)
    for k in range(1, 4):
        obs = ctl.observe(reading)
        w = 2 * np.pi * 1.9 * 0.02 * k
        np.testing.assert_allclose(obs[11:15], 0.15 * np.array([np.cos(w), np.sin(w), np.cos(2 * w), np.sin(2 * w)]),
                                   atol=1e-6)
        np.testing.assert_array_equal(obs[15:23], 0.0)
    assert policy(obs).shape == (16,)


def test_a_gait_reference_policy_exports_it_and_the_runtime_adds_it_ramped(tmp_path):
    """``env.gait_reference``: the metadata carries the shipped Fourier coefficients and the ramp;
    with the action filter made the identity, the runtime's target for a zero action is
    q_nom + s_k * series(2 pi f dt k), s_k rising by dt / ramp per tick while the command moves."""
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import LowPass, OnnxPolicy
    from bruce_rl.deploy.robot import SensorReading
    from bruce_rl.deploy.runtime import PolicyRuntime
    from bruce_rl.env import gait_reference

    folder = make_policy(tmp_path / "p", gyro="xyz", gait_clock=True, gait_reference=True)
    policy = OnnxPolicy(export(folder, tmp_path / "p.onnx")["output"])
    shipped = json.loads(gait_reference.DEFAULT_PATH.read_text())["coefficients"]
    np.testing.assert_allclose(policy.config.gait_reference, shipped, atol=1e-7)
    assert policy.config.gait_reference_ramp_s == pytest.approx(0.5)
    cfg = dataclasses.replace(policy.config, action_filter=LowPass(None, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.0))
    ctl = PolicyRuntime(policy, cfg, command=(0.15, 0.0, 0.0))
    reading = SensorReading(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), cfg.q_nom)
    ctl.reset(reading)
    c = np.asarray(shipped)
    for k in range(1, 31):
        ctl.observe(reading)
        phase = 2 * np.pi * 1.9 * 0.02 * k
        offset = sum(c[2 * i] * np.cos((i + 1) * phase) + c[2 * i + 1] * np.sin((i + 1) * phase) for i in range(4))
        expected = np.clip(cfg.q_nom + min(1.0, 0.04 * k) * offset, cfg.ctrl_lo, cfg.ctrl_hi)
        np.testing.assert_allclose(ctl.act(np.zeros(16), cfg.q_nom), expected, atol=1e-5)
    # a policy without one adds nothing
    plain = OnnxPolicy(export(make_policy(tmp_path / "q", gyro="xyz", gait_clock=True), tmp_path / "q.onnx")["output"])
    assert plain.config.gait_reference is None


def _edit_observation_metadata(src, dst, edit):
    """A copy of ONNX file ``src`` at ``dst`` whose ``observation`` metadata ``edit(dict)`` changed."""
    import onnx

    model = onnx.load(str(src))
    for p in model.metadata_props:
        if p.key == "observation":
            d = json.loads(p.value)
            edit(d)
            p.value = json.dumps(d)
    dst.write_bytes(model.SerializeToString())
    return dst


def test_mismatched_or_missing_inputs_are_refused_clearly(exported, tmp_path):
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import OnnxPolicy

    _, path, _ = exported
    # claim 4 frames of history where the network takes 5
    bad = _edit_observation_metadata(path, tmp_path / "bad.onnx",
                                     lambda d: d.update(history=4, size=4 * d["frame_size"]))
    with pytest.raises(UserError, match=r"takes observations of 195 entries but its metadata describes 4 frames"):
        OnnxPolicy(bad)
    with pytest.raises(UserError, match="not found"):
        OnnxPolicy(tmp_path / "nothing.onnx")
    # export: missing policy, missing output folder, output is a folder: clear errors, no file
    with pytest.raises(UserError, match="policy .* not found"):
        export(tmp_path / "no_policy", tmp_path / "x.onnx")
    folder = exported[0]
    with pytest.raises(UserError, match="does not exist"):
        export(folder, tmp_path / "missing" / "x.onnx")
    with pytest.raises(UserError, match="is a directory"):
        export(folder, tmp_path)
    assert not (tmp_path / "x.onnx").exists() and not list(tmp_path.glob(".*tmp"))


def _sway(seconds=3.0, seed=1, force_n=2.0):
    """A recorded trajectory: the robot holding its nominal pose, pushed at the base by a sinusoidal
    horizontal force until it sways and topples (tilt from the IMU's ~2 deg mounting error to ~90
    deg, ground impact included); the IMU readings with SimRobot's sensor noise, gyro bias and
    mounting tilt, and the IMU's true orientation."""
    from bruce_rl.deploy.robot import SensorNoise, SimRobot

    robot = SimRobot(noise=SensorNoise(), randomization=None)
    robot.reset(seed)
    base = robot.model.body("base_link").id
    robot.send(robot.bm.q_nom)
    rec = []
    for _ in range(int(seconds / 0.002)):
        t = robot.time()
        robot.data.xfrc_applied[base, :2] = [force_n * math.sin(2 * math.pi * 1.0 * t),
                                             force_n * math.sin(2 * math.pi * 0.7 * t)]
        r = robot.read()
        rec.append((r.time_s, r.gyro.copy(), r.acc.copy(), robot.true_quat()))
        robot.sleep_until(t + 0.002)
    return rec


def _angle_deg(u, v):
    return math.degrees(math.acos(np.clip(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1)))


def test_madgwick_tracks_the_simulated_tilt_within_a_few_degrees():
    from bruce_rl.env.madgwick import Madgwick

    rec = _sway()
    f = Madgwick(beta=0.05)
    f.reset(rec[0][2])
    errors, tilts = [], []
    for (t0, *_), (t1, gyro, acc, q_true) in zip(rec, rec[1:]):
        q = f.update(gyro, acc, t1 - t0)
        # gravity direction in the IMU frame, both from first principles: third row of R(q)
        up_est = _rot(q)[2]
        up_true = _rot(q_true)[2]
        errors.append(_angle_deg(up_est, up_true))
        tilts.append(_angle_deg(up_true, [0, 0, 1]))
    assert max(tilts) - min(tilts) > 30.0, "the trajectory must tilt the robot for the test to mean anything"
    assert max(errors) < 5.0, f"tilt error up to {max(errors):.2f} deg"
    assert np.mean(errors) < 2.0, f"mean tilt error {np.mean(errors):.2f} deg"


def _rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("axis, angle_deg, expected", [
    ("x", 30.0, (0.0, -0.5, -math.sqrt(3) / 2)),   # rolled +30 deg about x: gravity towards -y
    ("y", 30.0, (0.5, 0.0, -math.sqrt(3) / 2)),    # pitched +30 deg about y (nose down): towards +x
    ("x", 0.0, (0.0, 0.0, -1.0)),
])
def test_projected_gravity_signs_match_the_environment(axis, angle_deg, expected):
    """A robot body tilted by a known rotation, at rest: the runtime's gravity (Madgwick from the
    simulated accelerometer) equals the environment's (``projected_gravity`` of the true
    orientation), equals the hand-computed vector, and is minus the normalised accelerometer."""
    import mujoco

    from bruce_rl.env.madgwick import Madgwick
    from bruce_rl.deploy.robot import SensorNoise, SimRobot
    from bruce_rl.env.observation import projected_gravity

    robot = SimRobot(noise=SensorNoise(0, 0, 0, 0, 0), randomization=None)
    m, d = robot.model, robot.data
    half = math.radians(angle_deg) / 2
    d.qpos[3:7] = [math.cos(half), math.sin(half) * (axis == "x"), math.sin(half) * (axis == "y"), 0.0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    # Held still in that pose (qacc = 0), the accelerometer reads what it reads on a supported body
    # at rest: the specific force -g, in the IMU frame.
    d.qacc[:] = 0.0
    mujoco.mj_rnePostConstraint(m, d)
    mujoco.mj_sensorAcc(m, d)
    r = robot.read()
    f = Madgwick(beta=0.05)
    f.reset(r.acc)
    for _ in range(50):
        f.update(r.gyro, r.acc, 0.002)
    g_runtime = projected_gravity(f.quat, xp=np)
    g_env = np.asarray(projected_gravity(jnp.asarray(robot.true_quat())))
    np.testing.assert_allclose(g_env, expected, atol=1e-5)
    np.testing.assert_allclose(g_runtime, expected, atol=1e-3)
    np.testing.assert_allclose(g_runtime, -r.acc / np.linalg.norm(r.acc), atol=1e-3)


def _knees_bent(folder):
    """A policy that bends both knees by the full action (+1 -> +action_scale rad) and keeps it: BRUCE
    cannot stand on it."""
    from bruce_rl.model import ACTUATORS

    return make_policy(folder, normalizer_spread=False, out_bias=[1.0 if "knee" in a else 0.0 for a in ACTUATORS])


def test_runtime_stands_the_simulated_robot(tmp_path):
    """The sim-as-hardware test of the whole path: ONNX file -> runtime (Madgwick, filters,
    history) -> SimRobot (MuJoCo C at 500 Hz, noisy sensors, randomised masses and gains).

    A fresh policy's actions are ~0 (a small last layer): it holds the nominal pose, which stands;
    a policy that bends the knees falls within the same time, or the test could not fail."""
    from bruce_rl.deploy.sim_eval import sim_survival
    from bruce_rl.deploy.export import export

    for backend in ("onnx", "numpy"):
        standing = export(make_policy(tmp_path / "fresh", normalizer_spread=False), tmp_path / "fresh.onnx")
        out = sim_survival(standing["output"], episodes=2, seconds=2.0, seed=0, backend=backend)
        assert out["survival"] == 1.0 and out["control_ticks"] == 2 * 100 and out["overruns"] == 0, out
    bent = export(_knees_bent(tmp_path / "bent"), tmp_path / "bent.onnx")
    fall = sim_survival(bent["output"], episodes=2, seconds=2.0, seed=0)
    assert fall["survival"] == 0.0 and fall["mean_time_to_fall_s"] < 1.5, fall


def test_committed_walking_policy_walks_through_the_runtime(tmp_path):
    """``policies/walk`` exported to ONNX and run by the runtime (Madgwick, gait clock, the policy's
    own gait trigger) on the randomised simulated robot: forward at a forward command, standing still
    at zero."""
    from pathlib import Path

    from bruce_rl.deploy.sim_eval import sim_survival
    from bruce_rl.deploy.export import export

    onnx_path = export(Path(__file__).parents[1] / "policies" / "walk", tmp_path / "walk.onnx")["output"]
    forward = sim_survival(onnx_path, episodes=2, seconds=6.0, seed=0, command=(0.2, 0.0, 0.0))
    assert forward["survival"] == 1.0 and forward["mean_velocity_xy_mps"][0] > 0.05
    still = sim_survival(onnx_path, episodes=2, seconds=6.0, seed=0)
    assert still["survival"] == 1.0 and np.abs(still["mean_velocity_xy_mps"]).max() < 0.02


def test_runtime_and_training_env_agree_on_a_fall(tmp_path):
    """The same policy, the same figure (survival over N episodes of T s) in the runtime on the
    simulated robot and in the training environment's evaluation: the knee-bending policy falls in
    both, at about the same time (the env adds its action and observation delays of up to 40 ms).
    (That the fresh policy stands in both is measured by `deploy-sim --compare-env`, see the docs.)"""
    from bruce_rl.deploy.sim_eval import env_survival, sim_survival
    from bruce_rl.deploy.export import export

    bent = _knees_bent(tmp_path / "bent")
    export(bent, tmp_path / "bent.onnx")
    env = env_survival(bent, episodes=2, seconds=1.5)
    sim = sim_survival(tmp_path / "bent.onnx", episodes=2, seconds=1.5)
    assert env["survival"] == sim["survival"] == 0.0
    assert abs(env["mean_time_to_fall_s"] - sim["mean_time_to_fall_s"]) < 0.3, (env, sim)


def test_runtime_modules_import_no_jax():
    """The runtime side (policy, runtime, robot, bench; the Madgwick filter in env/) must not import
    JAX itself: the robot's computer runs onnxruntime and numpy. (``bruce_rl.env.observation``/``filters``,
    shared with training, still import jax.numpy at module level; see docs/deployment.md.)"""
    import ast
    from pathlib import Path

    import bruce_rl.deploy as pkg

    root = Path(pkg.__file__).parent
    for name, path in [*((n, root / f"{n}.py") for n in ("policy", "runtime", "robot", "bench")),
                       ("madgwick", root.parent / "env" / "madgwick.py")]:
        tree = ast.parse(path.read_text())
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert not {m for m in mods if m.split(".")[0] in ("jax", "flax", "brax")}, (name, mods)
        assert "bruce_rl.training" not in mods and "bruce_rl.env.locomotion" not in mods, (name, mods)


# ---------------------------------------------------------------------- the start: gravity at rest


def _exported_mjcf_robot_model():
    """BRUCE as ``bruce-rl model export`` writes it and MuJoCo loads it back: the MJCF's keyframe
    rounds the base height to 6 digits, 0.4 um above the floor."""
    import mujoco

    from bruce_rl.model import build

    bm = build()
    return dataclasses.replace(bm, model=mujoco.MjModel.from_xml_string(bm.to_xml()))


@pytest.fixture(scope="module")
def stand_onnx(tmp_path_factory):
    """The committed standing policy (``policies/stand``), exported."""
    from pathlib import Path

    from bruce_rl.deploy.export import export

    out = tmp_path_factory.mktemp("stand") / "stand.onnx"
    return export(Path(__file__).parents[1] / "policies" / "stand", out)["output"]


def test_runtime_waits_for_gravity_where_the_first_reading_is_free_fall(stand_onnx):
    """The exported MJCF's robot starts 0.4 um in the air: its first accelerometer readings are free
    fall (~0 m/s^2), not gravity. A filter started from one points gravity anywhere and the
    standing policy falls within a second; the runtime waits until the robot has landed and is at
    rest, starts within ~2 deg of the true tilt, and the same policy stands."""
    from bruce_rl.deploy.sim_eval import sim_survival
    from bruce_rl.env.madgwick import quat_from_accelerometer
    from bruce_rl.deploy.robot import SimRobot
    from bruce_rl.deploy.runtime import GravityWait, wait_for_gravity

    bm = _exported_mjcf_robot_model()
    robot = SimRobot(bm=bm)
    robot.reset(0)
    assert robot.data.ncon == 0, "the scenario needs a keyframe that does not touch the floor"
    assert np.linalg.norm(robot.read().acc) < 0.5                         # free fall, within the sensor noise
    _, gravity, waited = wait_for_gravity(robot, 500.0, GravityWait())
    assert 0.1 <= waited < 1.0 and robot.data.ncon > 0                  # landed, settled, 50 samples at rest
    assert abs(np.linalg.norm(gravity) - 9.81) < 0.5
    up_est, up_true = _rot(quat_from_accelerometer(gravity))[2], _rot(robot.true_quat())[2]
    assert _angle_deg(up_est, up_true) < 3.0

    # "before": a wait that accepts any first sample, i.e. the filter started from it
    anything = GravityWait(tolerance_mps2=math.inf, gyro_max_rps=math.inf, samples=1)
    before = sim_survival(stand_onnx, episodes=2, seconds=2.0, seed=0, bm=bm, wait=anything)
    assert before["survival"] == 0.0 and before["mean_time_to_fall_s"] < 1.0, before
    after = sim_survival(stand_onnx, episodes=2, seconds=2.0, seed=0, bm=bm)
    assert after["survival"] == 1.0 and after["control_ticks"] == 2 * 100, after
    assert 0.1 <= after["wait_for_gravity_s"]["mean"] <= after["wait_for_gravity_s"]["max"] < 1.0, after


def _imu_not_ready(**kw):
    """SimRobot at rest behind a driver whose IMU never delivers (zeros, what drivers commonly
    report before the IMU is initialised)."""
    from bruce_rl.deploy.robot import SimRobot

    class Robot(SimRobot):
        def read(self):
            return dataclasses.replace(super().read(), acc=np.zeros(3), gyro=np.zeros(3))

    return Robot(**kw)


@pytest.mark.parametrize("case", ["imu_not_ready", "free_fall"])
def test_runtime_refuses_to_start_without_gravity(case, tmp_path):
    """No gravity reading within the timeout: a UserError that names the problem (the readings,
    what rest reads) and the fix; no target has been sent (the servos still hold the keyframe)."""
    import mujoco

    from bruce_rl.deploy.policy import OnnxPolicy
    from bruce_rl.deploy.robot import SimRobot
    from bruce_rl.deploy.runtime import GravityWait, PolicyRuntime, run

    sent = []
    if case == "imu_not_ready":
        robot = _imu_not_ready(randomization=None)
    else:
        robot = SimRobot(randomization=None)
        robot.data.qpos[2] += 10.0          # dropped from 10 m: 1.4 s of free fall
        mujoco.mj_forward(robot.model, robot.data)
    robot.send = sent.append
    ctrl0 = robot.data.ctrl.copy()
    policy = OnnxPolicy(_linear_onnx(tmp_path / "zero.onnx", np.zeros((5 * 41, ACT))))
    with pytest.raises(UserError, match=r"no gravity reading .* \|a\| = 0\.\d\d to 0\.\d\d m/s\^2 .* "
                                        r"stand the robot still on its feet") as e:
        run(robot, PolicyRuntime(policy, policy.config), 1.0, wait=GravityWait(timeout_s=0.5))
    assert "0 consecutive samples at rest, 50 needed" in str(e.value)
    assert sent == [] and np.array_equal(robot.data.ctrl, ctrl0)
    assert robot.time() == pytest.approx(0.5, abs=0.01)                 # it gave up at the timeout


def test_gravity_wait_settings_are_checked():
    from bruce_rl.deploy.runtime import GravityWait

    for bad in ({"samples": 0}, {"timeout_s": 0.0}, {"tolerance_mps2": -1.0}, {"gyro_max_rps": 0.0}):
        with pytest.raises(ValueError, match="GravityWait needs"):
            GravityWait(**bad)


# ---------------------------------------------------------------------- deploy-sim --compare-env


def _knees_bent_when_commanded(folder):
    """A policy that holds the nominal pose at a zero command and bends both knees fully when the
    command asks for forward speed: knee actions swish(20 vx), 3.9 at vx = 0.2 (clipped to 1)."""
    from bruce_rl.env import observation
    from bruce_rl.model import ACTUATORS

    vx = _offsets(observation.Layout("yaw", False))["command"]

    def edit(params):
        p = params["params"]
        hidden, out = p["MLP_0"]["hidden_0"], p["Dense_0"]
        hidden["kernel"] = jnp.zeros_like(hidden["kernel"]).at[vx, 0].set(20.0)
        hidden["bias"] = jnp.zeros_like(hidden["bias"])
        knees = [i for i, a in enumerate(ACTUATORS) if "knee" in a]
        out["kernel"] = jnp.zeros_like(out["kernel"]).at[0, jnp.asarray(knees)].set(1.0)
        out["bias"] = jnp.zeros_like(out["bias"])
        return params

    return make_policy(folder, hidden=(4,), normalizer_spread=False, edit=edit)


def test_deploy_sim_compare_env_runs_the_env_at_the_command_and_seed(tmp_path):
    """``deploy-sim --compare-env --command 0.2 0 0 --seed 3``: the environment side gets the
    command (the policy bends its knees only when commanded to move, so it falls there only with
    the command; the stand stage's own command is zero) and the seed, as the runtime side does."""
    import argparse

    from bruce_rl.deploy.cli import add_cli
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import OnnxPolicy
    from bruce_rl.model import ACTUATORS

    folder = _knees_bent_when_commanded(tmp_path / "gated")
    # the gate itself, on the exported network: zero action at rest, full knee bend at vx = 0.2
    pol = OnnxPolicy(export(folder, tmp_path / "gated.onnx")["output"])
    obs = np.zeros(pol.config.observation_size, np.float32)
    np.testing.assert_array_equal(pol(obs), 0.0)
    obs[_offsets(pol.config.observation_layout)["command"]] = 0.2
    knee = np.array(["knee" in a for a in ACTUATORS])
    assert pol(obs)[knee].min() > 1.0 and np.abs(pol(obs)[~knee]).max() == 0.0

    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    out = tmp_path / "sim.json"
    args = parser.parse_args(["deploy-sim", "--policy", str(folder), "--episodes", "2", "--seconds", "1.5",
                              "--command", "0.2", "0", "0", "--seed", "3", "--compare-env", "--json", str(out)])
    assert args.func(args) == 0
    got = json.loads(out.read_text())
    for side in ("runtime", "env"):
        assert got[side]["survival"] == 0.0 and got[side]["mean_time_to_fall_s"] < 1.5, got[side]
        assert got[side]["command"] == [0.2, 0.0, 0.0] and got[side]["seed"] == 3, got[side]


def test_fixed_command_makes_every_draw_the_command():
    """The environment's own command sampler (``LocomotionEnv._sample_command``, at reset and every
    resample) on ``fixed_command``'s config draws the command, from the walk stage's random ones."""
    from bruce_rl.deploy.sim_eval import fixed_command
    from bruce_rl.env.config import stage
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.model import build

    walk = dataclasses.replace(stage("walk"), terrain="flat")
    env = LocomotionEnv(build(), dataclasses.replace(walk, commands=fixed_command(walk.commands, (0.2, -0.05, 0.3))))
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    for scale in (1.0, 0.0):    # the stage's ranges, and the command curriculum's start box
        draws = jax.vmap(lambda k: env._sample_command(k, scale))(keys)   # noqa: B023 (used at once)
        np.testing.assert_allclose(draws, np.broadcast_to([0.2, -0.05, 0.3], (64, 3)), atol=1e-7)
    with pytest.raises(UserError, match="three numbers"):
        fixed_command(walk.commands, (0.2, 0.0))


# ---------------------------------------------------------------------- closed loop through the runtime


def _offsets(layout) -> dict:
    """Start index of each entry of one observation frame."""
    out, i = {}, 0
    for name, size in layout.entries:
        out[name] = i
        i += size
    return out


def _linear_onnx(path, kernel, action_space="residual_previous"):
    """An ONNX policy ``a = obs @ kernel`` (no hidden layer, identity normaliser) written by the
    export's own graph and metadata builder (``export.build_model``), for the stand stage with all
    three gyro rates and ``action_space``."""
    import types

    from bruce_rl.deploy.export import build_model
    from bruce_rl.env import observation
    from bruce_rl.env.config import paper_stage
    from bruce_rl.model import ACTUATORS, build
    from bruce_rl.config_io import to_dict

    env_cfg = dataclasses.replace(paper_stage("stand"), gyro="xyz", action_space=action_space)
    n = env_cfg.history * observation.Layout("xyz", False).size
    assert kernel.shape == (n, ACT)
    bm = build()
    lo, hi = bm.model.actuator_ctrlrange.T
    norm = types.SimpleNamespace(mean={"state": np.zeros(n, np.float32)}, std={"state": np.ones(n, np.float32)})
    params = {"params": {"MLP_0": {}, "Dense_0": {"kernel": np.asarray(kernel, np.float32),
                                                   "bias": np.zeros(ACT, np.float32)}}}
    meta = {"env": to_dict(env_cfg), "ppo": {"distribution": "normal", "normalize_observations": True},
            "observation_size": n, "action_size": ACT, "actuators": list(ACTUATORS)}
    model = build_model(norm, params, meta, bm.q_nom, lo, hi, {"policy": "tests/test_deploy.py (hand-written)"})
    path.write_bytes(model.SerializeToString())
    return path


def _platform_model():
    """BRUCE standing on a 0.6 x 0.6 m board (a mocap body, the floor's contact settings) whose top
    is the floor's height; the floor itself 1 m lower. Returns (model, the feet's centre)."""
    import mujoco

    from bruce_rl.model import build

    bm = build()
    d = mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(bm.model, d, bm.model.key("home").id)
    mujoco.mj_forward(bm.model, d)
    centre = np.mean([d.contact[i].pos for i in range(d.ncon)], axis=0) * [1, 1, 0]
    floor = bm.spec.geom("floor")
    board = bm.spec.worldbody.add_body(name="board", mocap=True, pos=centre - [0, 0, 0.02])
    board.add_geom(name="board", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.3, 0.3, 0.02], friction=floor.friction,
                   condim=floor.condim, solref=floor.solref, solimp=floor.solimp)
    floor.pos = [0.0, 0.0, -1.0]
    return dataclasses.replace(bm, model=bm.spec.compile()), centre


def _tilting_board(bm, centre, angle_rad, rate_rps, **kw):
    """SimRobot on the board of ``_platform_model``, which tilts nose-down about the feet's centre
    (the y axis) at ``rate_rps`` from 0.2 s after the runtime's first target, up to ``angle_rad``:
    a ramp the robot is carried onto while standing. The board moves every physics step, the
    robot only through its contacts."""
    import mujoco

    from bruce_rl.deploy.robot import SimRobot

    class Robot(SimRobot):
        def reset(self, seed):
            super().reset(seed)
            self.started = None

        def send(self, targets):
            if self.started is None:
                self.started = self.time()
            super().send(targets)

        def board_angle(self):
            if self.started is None:
                return 0.0
            return min(angle_rad, max(0.0, self.data.time - self.started - 0.2) * rate_rps)

        def sleep_until(self, t):
            half = 0.5 * self.model.opt.timestep
            while self.data.time < t - half:
                a = self.board_angle()
                self.data.mocap_quat[0] = [math.cos(a / 2), 0.0, math.sin(a / 2), 0.0]
                self.data.mocap_pos[0] = centre + [-0.02 * math.sin(a), 0.0, -0.02 * math.cos(a)]
                mujoco.mj_step(self.model, self.data)

    return Robot(bm=bm, **kw)


def _posture_feedback(kg, kw, kq):
    """The hand-written policy's kernel. With ``residual_previous`` each tick adds ``scale * a`` to
    the held targets, so every term integrates:

    * ankles (both): ``+kg`` x projected gravity x per tick (turn the ankles until the body is
      upright: a slope needs a steady ankle angle, which only an integral keeps without error) and
      ``+kw`` x the pitch rate (integrated, a proportional term on the tilt's change that acts at once);
    * every other motor: ``-kq`` x its own ``q - q_nom`` (targets pulled back to the nominal pose).

    Positive forward pitch is +x gravity, +y rate (``test_projected_gravity_signs_match_the_environment``);
    a positive ankle action pitches the body back (measured: +0.05 rad tips it backwards)."""
    from bruce_rl.env import observation
    from bruce_rl.env.config import paper_stage
    from bruce_rl.model import ACTUATORS

    at = _offsets(observation.Layout("xyz", False))
    scale = paper_stage("stand").action_scale
    k = np.zeros((5 * 41, ACT))
    for j, name in enumerate(ACTUATORS):
        if name.startswith("ankle_motor"):
            k[at["projected_gravity"] + 0, j] = kg / scale
            k[at["gyro"] + 1, j] = kw / scale
        else:
            k[at["q_minus_q_nom"] + j, j] = -kq / scale
    return k


def test_closed_loop_feedback_stands_on_a_tilting_board_only_with_the_right_signs(tmp_path):
    """A hand-written linear feedback on gravity, gyro and encoders, written as an ONNX file by the
    export's builder and run by the runtime (OnnxPolicy, Madgwick, history, action pipeline) on
    SimRobot (noisy sensors, randomised masses and gains), while the board it stands on tilts to 12
    deg at 4 deg/s. Holding the nominal pose (the zero action) tips forward once the board is at
    8-10 deg; the feedback turns the ankles and keeps the body near upright; with any one of its
    three signs flipped (what a runtime delivering that signal with the wrong sign would do to it)
    it falls. Measured over seeds 0-7: the right one stands in all, the four others fall in all, the
    zero action at 2.3-2.6 s, a flipped sign at 1.2-2.9 s."""
    from bruce_rl.deploy.policy import OnnxPolicy
    from bruce_rl.deploy.robot import SensorNoise
    from bruce_rl.deploy.runtime import PolicyRuntime, run
    from bruce_rl.env.observation import projected_gravity

    bm, centre = _platform_model()
    angle = math.radians(12.0)
    # no IMU mounting error: this feedback levels the IMU, it cannot know how the IMU sits on the body
    robot = _tilting_board(bm, centre, angle, math.radians(4.0), noise=SensorNoise(imu_tilt_rad=0.0))
    gains = {"right": (0.02, 0.02, 0.1), "zero action": (0.0, 0.0, 0.0), "gravity flipped": (-0.02, 0.02, 0.1),
             "gyro flipped": (0.02, -0.02, 0.1), "encoders flipped": (0.02, 0.02, -0.1)}
    fell_at, tilt_deg = {}, []
    for name, (kg, kw, kq) in gains.items():
        k = _posture_feedback(kg, kw, kq)
        policy = OnnxPolicy(_linear_onnx(tmp_path / f"{name}.onnx", k))
        obs = np.random.default_rng(0).normal(0, 1, (3, k.shape[0])).astype(np.float32)
        np.testing.assert_allclose(policy(obs), obs @ k, atol=1e-5)      # the file is the linear map
        for seed in (0, 1):
            robot.reset(seed)
            log = run(robot, PolicyRuntime(policy, policy.config), 4.0, stop=robot.fell)
            fell_at[name, seed] = log.seconds if log.stopped_early else None
            if name == "right":
                assert robot.board_angle() == pytest.approx(angle)
                tilt_deg.append(math.degrees(math.acos(-projected_gravity(robot.true_quat(), xp=np)[2])))
    assert fell_at["right", 0] is None and fell_at["right", 1] is None, fell_at
    # the body, not the board, is level: within 5 deg of upright (12 had it kept its pose on the
    # board; measured 2.6-3.5 deg, the integral still closing the gap 0.8 s after the board stopped)
    assert max(tilt_deg) < 5.0, tilt_deg
    for (name, seed), t in fell_at.items():
        if name != "right":
            assert t is not None and t < 3.5, (name, seed, fell_at)


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="CPU affinity is Linux's")
def test_bench_inference_pinned_to_a_core_gives_the_process_its_cores_back(exported):
    from bruce_rl.deploy.bench import bench_inference

    before = os.sched_getaffinity(0)
    core = min(before)
    r = bench_inference(exported[1], n=20, warmup=2, core=core)
    assert r["affinity"] == [core] and r["onnxruntime"]["calls"] == 20
    assert os.sched_getaffinity(0) == before
