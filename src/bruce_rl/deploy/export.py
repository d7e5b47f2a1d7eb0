"""Policy folder -> ONNX file (`bruce-rl export`): the network, its normaliser and its metadata.

The graph is written node by node with ``onnx.helper`` from the parameter arrays (no torch, no
tracing): ``(obs - mean) / std`` (Brax's ``running_statistics.normalize`` without clipping, as
``ppo.make_networks`` uses it), the hidden Dense layers with swish (``x * sigmoid(x)``, opset 17
has no Swish op), and the output layer. For the "normal" distribution the deterministic action is
the mean ``loc`` (``PolicyModuleWithStd``: the std is a separate parameter and is dropped); for
"tanh_normal" it is ``tanh`` of the first half of the MLP's output. Before anything is written the
exported graph is run with onnxruntime against the JAX policy (``TrainedPolicy.act``) on random
observations; a difference above ``TOLERANCE`` refuses the export.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bruce_rl.config_io import to_dict
from bruce_rl.deploy import policy as deploy_policy
from bruce_rl.env.config import ModelConfig
from bruce_rl.files import UserError, atomic_write

TOLERANCE = 1e-5
OPSET = 17
IR_VERSION = 8       # read by every onnxruntime since 1.10 (the ARM computer may carry an old one)
#: Madgwick gain (ASSUMED; Madgwick's report suggests sqrt(3/4) x the gyro's error, ~0.04 for
#: 3 deg/s) and the rate the IMU feeds it (the sim robot's physics rate, 500 Hz).
DEFAULT_BETA, DEFAULT_IMU_HZ = 0.05, 500.0


def _dense_layers(policy_params: dict, distribution: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Kernels and biases in order, by their flax names (``hidden_0``, ..., then ``Dense_0``)."""
    p = policy_params["params"]
    if distribution == "normal":           # PolicyModuleWithStd: MLP_0 (activate_final) + Dense_0 = loc
        mlp, out = p["MLP_0"], [p["Dense_0"]]
    else:                                   # MLP whose last layer gives (loc, scale)
        mlp, out = p, []
    hidden = sorted((k for k in mlp if k.startswith("hidden_")), key=lambda k: int(k.split("_")[1]))
    layers = [mlp[k] for k in hidden] + out
    return [(np.asarray(x["kernel"], np.float32), np.asarray(x["bias"], np.float32)) for x in layers]


def build_model(normalizer, policy_params, meta: dict, q_nom, ctrl_lo, ctrl_hi, source: dict,
                imu_rate_hz: float = DEFAULT_IMU_HZ, madgwick_beta: float = DEFAULT_BETA):
    """The ONNX ModelProto of a loaded policy (``bruce_rl.policy.load``'s parameters and meta)."""
    import onnx
    from onnx import helper

    ppo = meta["ppo"]
    n_obs = int(meta["observation_size"])
    mean = np.asarray(normalizer.mean["state"], np.float32)
    std = np.asarray(normalizer.std["state"], np.float32)
    if not ppo.get("normalize_observations", True):
        mean, std = np.zeros(n_obs, np.float32), np.ones(n_obs, np.float32)
    layers = _dense_layers(policy_params, ppo["distribution"])
    model = _graph(mean, std, layers, ppo["distribution"], n_obs, int(meta["action_size"]))
    sections = _metadata(meta, layers, q_nom, ctrl_lo, ctrl_hi, source, imu_rate_hz, madgwick_beta)
    helper.set_model_props(model, {k: json.dumps(v) for k, v in sections.items()})
    onnx.checker.check_model(model)
    return model


def _graph(mean: np.ndarray, std: np.ndarray, layers: list, distribution: str, n_obs: int, n_act: int):
    """The network as an ONNX graph: normaliser, Dense layers with swish, the deterministic action."""
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(mean, "obs_mean"), numpy_helper.from_array(std, "obs_std")]
    nodes = [helper.make_node("Sub", [deploy_policy.INPUT, "obs_mean"], ["centred"]),
             helper.make_node("Div", ["centred", "obs_std"], ["x0"])]
    x = "x0"
    for i, (w, b) in enumerate(layers):
        inits += [numpy_helper.from_array(w, f"layer{i}.kernel"), numpy_helper.from_array(b, f"layer{i}.bias")]
        nodes += [helper.make_node("MatMul", [x, f"layer{i}.kernel"], [f"mm{i}"]),
                  helper.make_node("Add", [f"mm{i}", f"layer{i}.bias"], [f"z{i}"])]
        x = f"z{i}"
        if i < len(layers) - 1:
            nodes += [helper.make_node("Sigmoid", [x], [f"sig{i}"]),
                      helper.make_node("Mul", [x, f"sig{i}"], [f"h{i}"])]
            x = f"h{i}"
    if distribution == "tanh_normal":
        inits += [numpy_helper.from_array(np.array(v, np.int64), n) for n, v in
                  (("loc_start", [0]), ("loc_end", [n_act]), ("loc_axis", [-1]))]
        nodes += [helper.make_node("Slice", [x, "loc_start", "loc_end", "loc_axis"], ["loc"]),
                  helper.make_node("Tanh", ["loc"], [deploy_policy.OUTPUT])]
    else:
        nodes += [helper.make_node("Identity", [x], [deploy_policy.OUTPUT])]
    graph = helper.make_graph(
        nodes, "bruce_rl_policy",
        [helper.make_tensor_value_info(deploy_policy.INPUT, TensorProto.FLOAT, ["batch", n_obs])],
        [helper.make_tensor_value_info(deploy_policy.OUTPUT, TensorProto.FLOAT, ["batch", n_act])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="bruce-rl")
    model.ir_version = IR_VERSION
    return model


def _gait_reference(meta: dict) -> dict:
    """The walk stage's gait reference the policy adds to its targets, when it uses one."""
    env = meta["env"]
    if not env.get("gait_reference", False):
        return {}
    from bruce_rl.env import gait_reference

    # the one the environment adds (env/data/gait_reference.json), with the same checks
    ref = gait_reference.for_clock(float(env["reward_shape"]["gait_frequency_hz"]), meta["actuators"])
    return {"gait_reference": {"harmonics": ref.harmonics, "coefficients": ref.coefficients.tolist(),
                               "ramp_s": float(env["gait_reference_ramp_s"]),
                               "targets": "+ stride * sum_k A_k cos(k phi) + B_k sin(k phi)"}}


def _metadata(meta: dict, layers: list, q_nom, ctrl_lo, ctrl_hi, source: dict, imu_rate_hz: float,
              madgwick_beta: float) -> dict:
    """The model's metadata sections (each stored as JSON): what the runtime needs to run the policy."""
    from bruce_rl.env import filters, observation

    env, n_obs, n_act = meta["env"], int(meta["observation_size"]), int(meta["action_size"])
    dt = float(env["control_dt_s"])
    f = env["filters"]

    def lowpass(cutoff, width):
        bw = filters.Butterworth.design(cutoff, 1.0 / dt)   # the training's design, coefficients stored
        return {"cutoff_hz": cutoff, "b": list(bw.b), "a": list(bw.a), "deadband": width}

    # policies from before these settings: the paper's layout
    layout = observation.Layout(env.get("gyro", "yaw"), bool(env.get("gait_clock", False)),
                                int(env.get("clock_command", 0)))
    shape = env["reward_shape"]
    clock = ({"gait_clock_hz": float(shape["gait_frequency_hz"]), "gait_clock_cmd_epsilon": float(shape["cmd_epsilon"]),
              "gait_clock_step_in_place": bool(env.get("commands", {}).get("step_probability", 0.0) > 0)}
             if layout.clock else {})
    reference = _gait_reference(meta)
    hold = float(env.get("gait", {}).get("trigger_hold_s", 0.0))
    # the last action entry, after the motors': a positive value runs the clock for this long
    trigger = {"gait_trigger_hold_s": hold} if hold > 0 else {}
    return {
        "format": deploy_policy.FORMAT,
        "observation": {"layout": [list(x) for x in layout.entries], "frame_size": layout.size,
                        "history": int(env["history"]), "size": n_obs, "order": "newest frame first",
                        "sensor_mask": layout.sensor_mask.tolist(), **clock},
        "action": {"size": n_act, "scale": float(env["action_scale"]), "space": env["action_space"],
                   "clip": [-1.0, 1.0], "q_nom": [float(v) for v in q_nom],
                   "ctrl_lo": [float(v) for v in ctrl_lo], "ctrl_hi": [float(v) for v in ctrl_hi],
                   "targets": "q_nom + scale * clip(a, -1, 1), clipped to [ctrl_lo, ctrl_hi], then low-pass",
                   **reference, **trigger},
        "actuators": list(meta["actuators"]),
        # when training called it a fall (the simulated robot's test, a real robot's safety stop)
        "termination": {"min_base_height_m": float(env["min_base_height_m"]), "max_tilt_rad": float(env["max_tilt_rad"]),
                        "test": "base site below min_base_height_m, or tilted past max_tilt_rad"},
        # the robot it was trained on (env.model, env.terrain): mechanisms closed and representation
        # (a policy from before a field existed was trained with that field's default)
        "model": {**to_dict(ModelConfig()), **env.get("model", {}), "terrain": env.get("terrain", "flat")},
        "rates": {"control_dt_s": dt, "control_hz": 1.0 / dt, "imu_hz": float(imu_rate_hz),
                  "physics_substeps": int(env["substeps"])},
        "filters": {"action": lowpass(f["action_cutoff_hz"], f["action_deadband_rad"]),
                    "observation": lowpass(f["obs_cutoff_hz"], f["obs_deadband"])},
        "madgwick": {"beta": float(madgwick_beta), "inputs": "gyro rad/s, accelerometer m/s^2, IMU frame"},
        "network": {"layers": len(layers), "hidden": [int(w.shape[1]) for w, _ in layers[:-1]],
                    "activation": "swish", "distribution": meta["ppo"]["distribution"],
                    "normalizer": "baked in: (obs - mean) / std, no clipping"},
        "source": source,
    }


def export(policy_path: str | Path, output: str | Path, imu_rate_hz: float = DEFAULT_IMU_HZ,
           madgwick_beta: float | None = None, check_samples: int = 256, seed: int = 0) -> dict:
    """Write ``output`` (whole or not at all); returns a summary incl. the measured ONNX-vs-JAX error.
    ``madgwick_beta``: the runtime filter's gain (default: the one the policy was trained with,
    ``env.madgwick_beta``, else ``DEFAULT_BETA``)."""
    output = Path(output)
    if output.is_dir():
        raise UserError(f"{output} is a directory: give a file name such as {output / 'policy.onnx'}")
    if not output.parent.is_dir():
        raise UserError(f"folder {output.parent} does not exist: create it first or choose another output path")
    if not (Path(policy_path) / "policy.msgpack").is_file() and not Path(policy_path).is_file():
        raise UserError(f"policy {policy_path} not found: give a policy folder (policy.msgpack + policy.json), "
                        f"e.g. runs/RUN/stand/policy")

    import hashlib

    import onnxruntime as ort

    from bruce_rl.env.locomotion import robot
    from bruce_rl.model import ACTUATORS
    from bruce_rl.policy import load

    trained = load(policy_path)
    normalizer, params, meta = trained.normalizer, trained.policy_params, trained.meta
    if list(meta["actuators"]) != list(ACTUATORS):
        raise UserError(f"policy {policy_path} drives {meta['actuators']}, this model's actuators are "
                        f"{list(ACTUATORS)}: export it with the bruce-rl version it was trained with")
    bm = robot(trained.env_config)         # the model it was trained on (its q_nom and ranges)
    m = bm.model
    if madgwick_beta is None:
        madgwick_beta = float(meta["env"].get("madgwick_beta", DEFAULT_BETA))
    blob = (Path(policy_path) / "policy.msgpack" if Path(policy_path).is_dir() else Path(policy_path)).read_bytes()
    source = {"policy": str(policy_path), "sha256": hashlib.sha256(blob).hexdigest(), "stage": meta.get("stage"),
              "provenance": meta.get("provenance", {})}
    model = build_model(normalizer, params, meta, bm.q_nom, m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1],
                        source, imu_rate_hz, madgwick_beta)
    blob_out = model.SerializeToString()

    # The check against the JAX policy, before writing: observations spread like the normaliser's
    # data (mean +- 3 std) so every unit of the network is exercised.
    n = int(meta["observation_size"])
    rng = np.random.default_rng(seed)
    std = np.asarray(normalizer.std["state"], np.float32)
    obs = (np.asarray(normalizer.mean["state"], np.float32) + 3.0 * std * rng.standard_normal((check_samples, n))
           ).astype(np.float32)
    want = np.asarray(trained.act(obs))
    got = ort.InferenceSession(blob_out, providers=["CPUExecutionProvider"]).run(None, {"obs": obs})[0]
    err = float(np.max(np.abs(got - want)))
    if not err <= TOLERANCE:
        raise UserError(f"exported graph differs from the JAX policy by {err:.3g} (> {TOLERANCE}): nothing written; "
                        f"report this with the policy file")
    atomic_write(output, blob_out)
    return {"output": str(output), "bytes": len(blob_out), "max_abs_error_vs_jax": err,
            "observation_size": n, "action_size": int(meta["action_size"]), "history": int(meta["env"]["history"])}
