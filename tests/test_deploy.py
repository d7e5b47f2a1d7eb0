"""Deployment: ONNX export vs the JAX policy, refusal of mismatched files, the Madgwick filter against
the simulator's ground truth, gravity sign conventions, and the runtime standing the simulated robot.

Policies are built programmatically (Brax networks, random weights, a non-trivial normaliser), so
no training is needed; small N and T keep the whole file well under a minute on 2 cores.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.files import UserError

ACT = 16


def make_policy(path, hidden=(32, 32), distribution="normal", seed=0, normalizer_spread=True, out_gain=1.0,
                out_bias=None, gyro="yaw", gait_clock=False, gait_reference=False):
    """A policy folder as training writes it (``save_policy``), without training. ``out_bias``:
    added to the output layer's bias (a constant action)."""
    from bruce_rl.env import observation
    from bruce_rl.env.config import stage
    from bruce_rl.env.locomotion import PRIVILEGED_SIZE
    from bruce_rl.model import ACTUATORS
    from bruce_rl.training.checkpoint import save_policy
    from bruce_rl.training.config import PPOConfig, to_dict
    from bruce_rl.training.ppo import fresh_policy_tree, make_networks

    cfg = PPOConfig(policy_hidden=hidden, distribution=distribution)
    env_cfg = dataclasses.replace(stage("stand"), gyro=gyro, gait_clock=gait_clock, gait_reference=gait_reference)
    n = env_cfg.history * observation.Layout(gyro, gait_clock).size
    net = make_networks(cfg, n, PRIVILEGED_SIZE, ACT)
    tree = fresh_policy_tree(net, n, PRIVILEGED_SIZE)
    params = net.policy_network.init(jax.random.PRNGKey(seed))
    if out_gain != 1.0:  # make actions O(1), so a 1e-5 agreement means something
        params = jax.tree_util.tree_map_with_path(
            lambda p, x: x * out_gain if "Dense_0" in jax.tree_util.keystr(p) else x, params)
    if out_bias is not None:
        params["params"]["Dense_0"]["bias"] = params["params"]["Dense_0"]["bias"] + jnp.asarray(out_bias, jnp.float32)
    norm = tree["normalizer"]
    if normalizer_spread:
        rng = np.random.default_rng(seed)
        norm = norm.replace(mean={**norm.mean, "state": jnp.asarray(rng.normal(0, 0.5, n), jnp.float32)},
                            std={**norm.std, "state": jnp.asarray(rng.uniform(0.05, 2.0, n), jnp.float32)})
    meta = {"ppo": to_dict(cfg), "env": to_dict(env_cfg), "stage": "stand", "observation_size": n,
            "privileged_size": PRIVILEGED_SIZE, "action_size": ACT, "actuators": list(ACTUATORS),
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

    from bruce_rl.env.config import stage
    from bruce_rl.model import ACTUATORS, build

    _, path, _ = exported
    meta = {p.key: json.loads(p.value) for p in onnx.load(str(path)).metadata_props}
    cfg = stage("stand")
    assert meta["observation"]["history"] == cfg.history == 5
    assert meta["observation"]["size"] == 5 * (1 + 3 + 3 + 16 + 16)
    assert meta["action"]["scale"] == cfg.action_scale
    np.testing.assert_allclose(meta["action"]["q_nom"], build().q_nom, atol=1e-7)
    assert meta["actuators"] == list(ACTUATORS) and meta["actuators"][0] == "hip_yaw_r"
    assert meta["rates"]["control_hz"] == pytest.approx(50.0)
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
    from bruce_rl.deploy.runtime import Controller
    from bruce_rl.model import build

    out = export(make_policy(tmp_path / "p", gyro="xyz"), tmp_path / "p.onnx")
    policy = OnnxPolicy(out["output"])
    cfg = policy.config
    assert cfg.layout[0] == ("gyro", 3) and cfg.frame_size == 41 and cfg.observation_size == 5 * 41
    q = build().q_nom
    ctl = Controller(policy, cfg)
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
    from bruce_rl.deploy.runtime import Controller
    from bruce_rl.model import build

    policy = OnnxPolicy(export(make_policy(tmp_path / "p", gyro="xyz", gait_clock=True), tmp_path / "p.onnx")["output"])
    cfg = policy.config
    assert cfg.gait_clock_hz == pytest.approx(1.9) and cfg.gait_clock_cmd_epsilon == pytest.approx(0.05)
    assert ("gait_clock", 2) in cfg.layout and cfg.frame_size == 43
    q = build().q_nom
    ctl = Controller(policy, cfg, command=(0.15, 0.0, 0.0))
    reading = SensorReading(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), q)
    ctl.reset(reading)
    for k in range(1, 6):
        obs = ctl.observe(reading)
        w = 2 * np.pi * 1.9 * 0.02 * k
        np.testing.assert_allclose(obs[9:11], [np.sin(w), np.cos(w)], atol=1e-6)
    assert policy(obs).shape == (16,)
    ctl.command = np.zeros(3, np.float32)   # standing: the clock held at phase pi
    np.testing.assert_allclose(ctl.observe(reading)[9:11], [0.0, -1.0], atol=1e-6)
    # metadata claiming a clock without its frequency is refused
    bad = _edit_observation_metadata(tmp_path / "p.onnx", tmp_path / "bad.onnx", lambda d: d.pop("gait_clock_hz"))
    with pytest.raises(UserError, match="gait_clock_hz"):
        OnnxPolicy(bad)


def test_a_gait_reference_policy_exports_it_and_the_runtime_adds_it_ramped(tmp_path):
    """``env.gait_reference``: the metadata carries the shipped Fourier coefficients and the ramp;
    with the action filter made the identity, the runtime's target for a zero action is
    q_nom + s_k * series(2 pi f dt k), s_k rising by dt / ramp per tick while the command moves."""
    from bruce_rl.deploy.export import export
    from bruce_rl.deploy.policy import LowPass, OnnxPolicy
    from bruce_rl.deploy.robot import SensorReading
    from bruce_rl.deploy.runtime import Controller
    from bruce_rl.env import gait_reference

    folder = make_policy(tmp_path / "p", gyro="xyz", gait_clock=True, gait_reference=True)
    policy = OnnxPolicy(export(folder, tmp_path / "p.onnx")["output"])
    shipped = json.loads(gait_reference.DEFAULT_PATH.read_text())["coefficients"]
    np.testing.assert_allclose(policy.config.gait_reference, shipped, atol=1e-7)
    assert policy.config.gait_reference_ramp_s == pytest.approx(0.5)
    cfg = dataclasses.replace(policy.config, action_filter=LowPass(None, (1.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.0))
    ctl = Controller(policy, cfg, command=(0.15, 0.0, 0.0))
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
    from bruce_rl.deploy.madgwick import Madgwick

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

    from bruce_rl.deploy.madgwick import Madgwick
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
    from bruce_rl.deploy.evaluate import sim_survival
    from bruce_rl.deploy.export import export

    for backend in ("onnx", "numpy"):
        standing = export(make_policy(tmp_path / "fresh", normalizer_spread=False), tmp_path / "fresh.onnx")
        out = sim_survival(standing["output"], episodes=2, seconds=2.0, seed=0, backend=backend)
        assert out["survival"] == 1.0 and out["control_ticks"] == 2 * 100 and out["overruns"] == 0, out
    bent = export(_knees_bent(tmp_path / "bent"), tmp_path / "bent.onnx")
    fall = sim_survival(bent["output"], episodes=2, seconds=2.0, seed=0)
    assert fall["survival"] == 0.0 and fall["mean_time_to_fall_s"] < 1.5, fall


def test_committed_walking_policy_walks_through_the_runtime(tmp_path):
    """``policies/walk`` exported to ONNX and run by the runtime (Madgwick, gait clock, gait
    reference) on the randomised simulated robot: forward at a forward command, in place at zero."""
    from pathlib import Path

    from bruce_rl.deploy.evaluate import sim_survival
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
    from bruce_rl.deploy.evaluate import env_survival, sim_survival
    from bruce_rl.deploy.export import export

    bent = _knees_bent(tmp_path / "bent")
    export(bent, tmp_path / "bent.onnx")
    env = env_survival(bent, episodes=2, seconds=1.5)
    sim = sim_survival(tmp_path / "bent.onnx", episodes=2, seconds=1.5)
    assert env["survival"] == sim["survival"] == 0.0
    assert abs(env["mean_time_to_fall_s"] - sim["mean_time_to_fall_s"]) < 0.3, (env, sim)


def test_runtime_modules_import_no_jax():
    """The runtime side (policy, madgwick, runtime, robot) must not import JAX itself: the robot's
    computer runs onnxruntime and numpy. (``bruce_rl.env.observation``/``filters``, shared with
    training, still import jax.numpy at module level; see docs/deployment.md.)"""
    import ast
    from pathlib import Path

    import bruce_rl.deploy as pkg

    for name in ("policy", "madgwick", "runtime", "robot", "bench"):
        tree = ast.parse((Path(pkg.__file__).parent / f"{name}.py").read_text())
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert not {m for m in mods if m.split(".")[0] in ("jax", "flax", "brax")}, (name, mods)
        assert "bruce_rl.training" not in mods and "bruce_rl.env.locomotion" not in mods, (name, mods)
