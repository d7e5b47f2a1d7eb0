"""The exported policy at run time: its metadata and two interchangeable forward passes.

An exported file (``export.py``) is a plain ONNX graph ``obs [batch, N] -> action [batch, A]``
with the observation normaliser baked in, and everything the runtime needs to build ``obs`` and
use ``action`` in its ``metadata_props`` (one JSON document per section, see ``SECTIONS``). This
module needs no JAX: ``onnx`` (protobuf) to read the file, ``onnxruntime`` or numpy to run it.

Loading checks the file against itself and against this version of the observation builder
(``bruce_rl.env.observation.Layout``): a graph whose input or output size disagrees with its
metadata, or a layout this code would build differently, is refused with a ``UserError``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from bruce_rl.files import UserError

FORMAT = "bruce-rl-onnx/1"
INPUT, OUTPUT = "obs", "action"
#: metadata_props keys, each a JSON document.
SECTIONS = ("format", "observation", "action", "actuators", "rates", "filters", "madgwick", "network", "source")


@dataclasses.dataclass(frozen=True)
class LowPass:
    """Second-order Butterworth as designed in training (``filters.Butterworth``), and a deadband."""

    cutoff_hz: float | None
    b: tuple[float, float, float]
    a: tuple[float, float, float]
    deadband: float


@dataclasses.dataclass(frozen=True)
class DeployConfig:
    """What the runtime needs beside the network, read from the ONNX metadata."""

    layout: tuple[tuple[str, int], ...]   # one observation frame: name -> size
    frame_size: int
    history: int                          # frames stacked newest first
    observation_size: int
    action_size: int
    action_scale: float
    action_space: str                     # position | residual | residual_previous (§IV-B)
    q_nom: np.ndarray                     # [A] nominal motor positions, rad
    ctrl_lo: np.ndarray                   # [A] motor target range
    ctrl_hi: np.ndarray
    actuators: tuple[str, ...]            # order of the action and of q in the observation
    control_dt_s: float                   # 0.02: the policy at 50 Hz (§V-B)
    imu_rate_hz: float                    # rate the Madgwick filter is fed at
    action_filter: LowPass
    obs_filter: LowPass
    madgwick_beta: float
    gait_clock_hz: float = 0.0            # frequency of the observation's gait clock (layouts with one) ...
    gait_clock_cmd_epsilon: float = 0.0   # ... held at pi for commands of this norm or less
    step_in_place: bool = False           # trained to step in place on order (the clock at zero velocity)
    gait_reference: np.ndarray | None = None   # [2K, A] Fourier coefficients added to the targets (env.gait_reference)
    gait_reference_ramp_s: float = 0.0    # its amplitude ramps over this time when the command starts or stops
    fall_limits: tuple[float, float] | None = None   # (min base height m, max tilt rad) of training; older files: None
    # > 0: the action's last entry is the gait trigger, which runs the clock this long (env/gait.py)
    gait_trigger_hold_s: float = 0.0

    @property
    def motors(self) -> int:
        """The action's motor entries (all of them but a gait trigger)."""
        return self.action_size - int(self.gait_trigger_hold_s > 0)

    @classmethod
    def from_metadata(cls, meta: dict[str, str], where: str) -> "DeployConfig":
        missing = [k for k in SECTIONS if k not in meta]
        if missing:
            raise UserError(f"{where} lacks the bruce-rl metadata {missing}: it is not a file `bruce-rl export` "
                            f"wrote; export the policy folder again")
        try:
            d = {k: json.loads(meta[k]) for k in SECTIONS}
        except json.JSONDecodeError as e:
            raise UserError(f"{where}: damaged metadata ({e}); export the policy again") from None
        if d["format"] != FORMAT:
            raise UserError(f"{where} has format {d['format']!r}, this runtime reads {FORMAT!r}: export it again "
                            f"with this version")
        o, a, r, f = d["observation"], d["action"], d["rates"], d["filters"]

        def lowpass(x):
            return LowPass(x["cutoff_hz"], tuple(x["b"]), tuple(x["a"]), float(x["deadband"]))

        cfg = cls(tuple((str(n), int(s)) for n, s in o["layout"]), int(o["frame_size"]), int(o["history"]),
                  int(o["size"]), int(a["size"]), float(a["scale"]), str(a["space"]),
                  np.asarray(a["q_nom"], np.float32), np.asarray(a["ctrl_lo"], np.float32),
                  np.asarray(a["ctrl_hi"], np.float32), tuple(d["actuators"]), float(r["control_dt_s"]),
                  float(r["imu_hz"]), lowpass(f["action"]), lowpass(f["observation"]), float(d["madgwick"]["beta"]),
                  float(o.get("gait_clock_hz", 0.0)), float(o.get("gait_clock_cmd_epsilon", 0.0)),
                  bool(o.get("gait_clock_step_in_place", False)),
                  *cls._reference(a.get("gait_reference"), where), cls._fall_limits(meta.get("termination")),
                  float(a.get("gait_trigger_hold_s", 0.0)))
        cfg.check(where)
        return cfg

    @staticmethod
    def _fall_limits(text: str | None) -> tuple[float, float] | None:
        if text is None:
            return None
        t = json.loads(text)
        return float(t["min_base_height_m"]), float(t["max_tilt_rad"])

    @staticmethod
    def _reference(ref, where: str) -> tuple:
        if ref is None:
            return None, 0.0
        try:
            return np.asarray(ref["coefficients"], np.float32), float(ref["ramp_s"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{where}: damaged gait_reference metadata ({e!r}); export the policy again") from None

    @property
    def observation_layout(self):
        """The environment's ``observation.Layout`` these frames follow (``check`` ensures there is one)."""
        from bruce_rl.env import observation

        return observation.Layout.from_entries(self.layout)

    def check(self, where: str) -> None:
        """Self-consistency, and agreement with the observation this code builds."""
        from bruce_rl.env import observation

        if self.frame_size != sum(n for _, n in self.layout) or self.observation_size != self.history * self.frame_size:
            raise UserError(f"{where}: metadata says {self.history} frames of {self.frame_size} "
                            f"({[s for _, s in self.layout]}) but an observation of {self.observation_size}: "
                            f"damaged metadata; export the policy again")
        if self.observation_layout is None:
            known = [list(layout.entries) for layout in observation.Layout.every()]
            raise UserError(f"{where} was trained on the observation layout {list(self.layout)}, this code builds "
                            f"only {known}: deploy it with the bruce-rl version it was trained with")
        if self.observation_layout.clock and not self.gait_clock_hz > 0:
            raise UserError(f"{where}: the observation has a gait clock but the metadata gives no gait_clock_hz > 0: "
                            f"damaged metadata; export the policy again")
        if self.gait_reference is not None:
            c = self.gait_reference
            if not self.observation_layout.clock or self.action_space != "position":
                raise UserError(f"{where}: a gait reference needs a gait clock and the position action space: "
                                f"damaged metadata; export the policy again")
            if c.ndim != 2 or c.shape[0] % 2 or c.shape[1] != self.motors:
                raise UserError(f"{where}: gait reference coefficients of shape {c.shape}, expected "
                                f"[2 x harmonics, {self.motors}]: damaged metadata; export the policy again")
        if self.gait_trigger_hold_s > 0 and not self.observation_layout.clock:
            raise UserError(f"{where}: a gait trigger needs a gait clock in the observation: damaged metadata; "
                            f"export the policy again")
        for name, v in (("q_nom", self.q_nom), ("ctrl_lo", self.ctrl_lo), ("ctrl_hi", self.ctrl_hi)):
            if v.shape != (self.motors,):
                raise UserError(f"{where}: {name} has {v.shape} entries, the action has {self.motors} motors")
        if len(self.actuators) != self.motors:
            raise UserError(f"{where}: {len(self.actuators)} actuator names for {self.motors} motor actions")
        if self.action_space not in ("position", "residual", "residual_previous"):
            raise UserError(f"{where}: unknown action space {self.action_space!r}")


def read_metadata(model) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def _dims(value_info) -> list:
    return [d.dim_value if d.HasField("dim_value") else d.dim_param for d in value_info.type.tensor_type.shape.dim]


def load_onnx(path: str | Path):
    """``(onnx.ModelProto, DeployConfig)``, refusing a file whose graph does not fit its metadata."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise UserError(f"ONNX policy {path} not found: create it with `bruce-rl export --policy FOLDER -o {path}`")
    try:
        model = onnx.load_from_string(path.read_bytes())
    except Exception as e:  # protobuf raises its own DecodeError
        raise UserError(f"{path} is not a readable ONNX file ({e}): export the policy again") from None
    cfg = DeployConfig.from_metadata(read_metadata(model), str(path))
    inputs, outputs = list(model.graph.input), list(model.graph.output)
    if [i.name for i in inputs] != [INPUT] or [o.name for o in outputs] != [OUTPUT]:
        raise UserError(f"{path}: graph takes {[i.name for i in inputs]} and gives {[o.name for o in outputs]}, "
                        f"expected [{INPUT!r}] -> [{OUTPUT!r}]: not a bruce-rl export")
    n_in, n_out = _dims(inputs[0])[-1], _dims(outputs[0])[-1]
    if n_in != cfg.observation_size:
        raise UserError(f"{path}: the network takes observations of {n_in} entries but its metadata describes "
                        f"{cfg.history} frames x {cfg.frame_size} = {cfg.observation_size}: the file was assembled "
                        f"from mismatched parts; export the policy folder again")
    if n_out != cfg.action_size:
        raise UserError(f"{path}: the network gives {n_out} actions but its metadata names {cfg.action_size} "
                        f"actions: export the policy folder again")
    return model, cfg


class OnnxPolicy:
    """onnxruntime on one thread (the onboard computer's budget, §V-B): ``obs [N] -> action [A]``."""

    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime as ort

        model, self.config = load_onnx(path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float32).reshape(-1, self.config.observation_size)
        y = self.session.run([OUTPUT], {INPUT: x})[0]
        return y.reshape(np.shape(obs)[:-1] + (self.config.action_size,))


class NumpyPolicy:
    """The same network as plain numpy, from the ONNX file's initializers (looked up by name)."""

    def __init__(self, path: str | Path):
        from onnx import numpy_helper

        model, self.config = load_onnx(path)
        net = json.loads(read_metadata(model)["network"])
        if net["activation"] != "swish":
            raise UserError(f"{path}: activation {net['activation']!r} is not implemented in the numpy forward pass")
        w = {t.name: numpy_helper.to_array(t).astype(np.float32) for t in model.graph.initializer}
        try:
            self.mean, self.std = w["obs_mean"], w["obs_std"]
            self.layers = [(w[f"layer{i}.kernel"], w[f"layer{i}.bias"]) for i in range(int(net["layers"]))]
        except KeyError as e:
            raise UserError(f"{path}: initializer {e} missing: not a bruce-rl export") from None
        self.tanh = net["distribution"] == "tanh_normal"
        self.action_size = self.config.action_size

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = (np.asarray(obs, np.float32) - self.mean) / self.std
        *hidden, (w_out, b_out) = self.layers
        for w, b in hidden:
            x = x @ w + b
            with np.errstate(over="ignore"):    # exp(-x) = inf for x << 0: the limit, -0, is right
                x = x / (1.0 + np.exp(-x))      # swish = x * sigmoid(x) (flax.linen.swish)
        x = x @ w_out + b_out
        if self.tanh:                           # tanh-normal: the mode is tanh(loc), loc the first half
            x = np.tanh(x[..., :self.action_size])
        return x


def load(path: str | Path, backend: str = "onnx"):
    if backend == "onnx":
        return OnnxPolicy(path)
    if backend == "numpy":
        return NumpyPolicy(path)
    raise UserError(f"unknown inference backend {backend!r}: choose onnx or numpy")
