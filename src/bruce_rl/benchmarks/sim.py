"""``bruce-rl bench sim``: the paper's simulation-overhead table (§V-A) on every physics engine.

Protocol (the same for every variant and engine): ``envs`` simulations start from the standing
keyframe ``home`` and are driven for ``steps`` physics steps by their position servos, whose
targets are the keyframe's motor targets plus a fixed random perturbation sequence (N(0, 0.1 rad),
a new sample every ``hold`` steps, i.e. every 20 ms policy step), drawn once from ``seed`` with
the shape ``[steps / hold, envs, nu]`` and reused for every variant; so contacts and constraints
are exercised, not a robot lying still. Reported per variant: wall time per env step (wall /
(steps x envs)), env steps per second, the compile (JIT) time of the rollout for MJX and Warp, and
the change relative to the serial ("simplified") model; median with min/max over the repeats.

Engines: ``mujoco`` (MuJoCo C, ``mujoco.batch.Batch`` on all cores), ``mjx`` (MJX, JAX
implementation) and ``warp`` (MuJoCo Warp through MJX's ``impl="warp"``), the latter two as one
jitted ``lax.scan`` of a vmapped ``mjx.step``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np

from bruce_rl.engines import ENGINES
from bruce_rl.engines.base import usable_cores
from bruce_rl.files import UserError

PAPER_VARIANTS = ("serial", "four_bar", "five_bar", "differential", "all")
#: The paper's row (MJX, 8,192 envs x 400 steps, RTX 4090): serial 0.52 us/step and 1,907,040
#: steps/s, JIT 16.07 s; relative to it four-bar 0 %, five-bar +1.2 %, differential +2.3 %,
#: all +3.4 % per step; JIT 0 / +4.3 / +6.9 / +10.5 %.
PAPER = {"serial": (0.52, 16.07), "four_bar": (0.0, 0.0), "five_bar": (1.2, 4.3), "differential": (2.3, 6.9),
         "all": (3.4, 10.5)}
NOISE_RAD = 0.1


@dataclasses.dataclass(frozen=True)
class SimBenchConfig:
    engine: str = "mujoco"
    envs: int | None = None          # None: 8,192 on a GPU, 256 (MuJoCo C) or 64 (MJX/Warp) on a CPU
    steps: int = 400
    hold: int = 10
    variants: tuple[str, ...] = PAPER_VARIANTS
    repeats: int = 3
    model_xml: tuple[str, ...] = ()
    seed: int = 0
    nthreads: int = 0                # MuJoCo C threads; 0: every core
    four_bar: str = "loop"
    five_bar: str = "loop"

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise UserError(f"--engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.steps < 1 or self.hold < 1 or self.steps % self.hold:
            raise UserError(f"--steps ({self.steps}) must be a positive multiple of the hold ({self.hold} steps)")
        if self.repeats < 1:
            raise UserError(f"--repeats must be >= 1, got {self.repeats}")
        if self.envs is not None and self.envs < 1:
            raise UserError(f"--envs must be >= 1, got {self.envs}")
        for v in self.variants:
            if v not in PAPER_VARIANTS:
                raise UserError(f"unknown variant {v!r}: choose from {', '.join(PAPER_VARIANTS)}")
        for path in self.model_xml:
            if not Path(path).is_file():
                raise UserError(f"--model-xml {path}: no such file")


# ---------------------------------------------------------------------- models and actions
def variant_mechanisms(variant: str) -> str:
    """The model's ``mechanisms`` option of a variant: serial is the model with none closed."""
    return "none" if variant == "serial" else variant


def variant_model(variant: str, four_bar: str = "loop", params=None, five_bar: str = "loop") -> mujoco.MjModel:
    from bruce_rl.model import BuildOptions, build
    from bruce_rl.model.params import OG_BRUCE

    return build(BuildOptions(mechanisms=variant_mechanisms(variant), four_bar=four_bar, five_bar=five_bar),
                 params or OG_BRUCE).model


def _keyframe(model: mujoco.MjModel) -> int:
    for i in range(model.nkey):
        if model.key(i).name == "home":
            return i
    return 0 if model.nkey else -1


def protocol_actions(model: mujoco.MjModel, steps: int, hold: int, envs: int, seed: int) -> np.ndarray:
    """Servo targets ``[steps / hold, envs, nu]``: the keyframe's ctrl plus the fixed perturbation.

    The perturbation depends only on ``seed`` and the shape, so every model with the same number
    of actuators gets exactly the same sequence.
    """
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, NOISE_RAD, size=(steps // hold, envs, model.nu))
    key = _keyframe(model)
    base = model.key_ctrl[key] if key >= 0 else np.zeros(model.nu)
    actions = base[None, None, :] + noise
    limited = model.actuator_ctrllimited.astype(bool)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    actions[..., limited] = np.clip(actions[..., limited], lo[limited], hi[limited])
    return actions


# ---------------------------------------------------------------------- engine runners
@dataclasses.dataclass
class Prepared:
    """A variant ready to time: ``run()`` steps every simulation through the whole protocol once
    and returns ``(wall_s, unstable)``; unstable counts MuJoCo C's instability warnings (each
    resets that simulation) or, on MJX/Warp, the envs whose state ended non-finite. A row with
    unstable > 0 times a different, broken simulation."""

    run: Callable[[], tuple[float, int]]
    compile_s: float | None


def prepare_mujoco(model: mujoco.MjModel, actions: np.ndarray, hold: int, nthreads: int = 0) -> Prepared:
    """MuJoCo C: ``mujoco.batch.Batch`` steps every simulation on a thread pool, ``hold`` steps a call."""
    from mujoco import batch as mjbatch

    envs = actions.shape[1]
    sims = mjbatch.Batch(model, nsim=envs, nthread=nthreads or len(usable_cores()))
    key = _keyframe(model)

    def run(acts: np.ndarray = actions) -> tuple[float, int]:
        warnings = [0]
        previous = mujoco.get_mju_user_warning()
        # MuJoCo resets a diverging simulation and warns: count the warnings instead of printing them.
        mujoco.set_mju_user_warning(lambda _msg: warnings.__setitem__(0, warnings[0] + 1))
        try:
            sims.reset(keyframe=key)
            start = time.perf_counter()
            for a in acts:
                sims.ctrl = a
                sims.step(nstep=hold)
            return time.perf_counter() - start, warnings[0]
        finally:
            mujoco.set_mju_user_warning(previous)

    run(actions[:2])  # warm the thread pool and caches, untimed
    return Prepared(run, None)


def prepare_mjx(model: mujoco.MjModel, actions: np.ndarray, hold: int, impl: str = "jax") -> Prepared:
    """MJX (``impl="jax"``): one jitted scan of a vmapped ``mjx.step``. MuJoCo Warp
    (``impl="warp"``): the same scan of the Warp engine's vmapped step (``hold`` substeps a call),
    whose data is made inside the vmap and sized for the batch there: one world's data broadcast
    to the batch, as for MJX, fails MJX's Warp wrapper ("Leaf node ndim (2) and expected ndim (1)
    do not match for path ... cdof_tri_col", mujoco-mjx 3.17.0)."""
    import jax
    import jax.numpy as jnp

    from bruce_rl.engines.base import MjxEngine
    from mujoco import mjx   # after bruce_rl.engines.base, which imports it without the warp notes

    envs = actions.shape[1]
    key = _keyframe(model)
    qpos0 = model.key_qpos[key] if key >= 0 else model.qpos0
    qvel0 = model.key_qvel[key] if key >= 0 else np.zeros(model.nv)
    ctrl0 = model.key_ctrl[key] if key >= 0 else np.zeros(model.nu)
    if impl == "warp":
        engine = MjxEngine(model, hold, impl="warp")
        qpos, qvel, ctrl = (jnp.asarray(np.broadcast_to(x, (envs, len(x))), jnp.float32) for x in (qpos0, qvel0, ctrl0))
        batch = jax.jit(jax.vmap(engine.init))(qpos, qvel, ctrl)
        step = jax.vmap(engine.step)

        def chunk(s, a):
            return step(s, a), None
    else:
        mx = mjx.put_model(model, impl=impl)
        d0 = mjx.make_data(model, impl=impl).replace(qpos=jnp.asarray(qpos0), qvel=jnp.asarray(qvel0),
                                                     ctrl=jnp.asarray(ctrl0))
        batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (envs, *jnp.shape(x))) if hasattr(x, "shape")
                                       else x, d0)
        mjx_step = jax.vmap(mjx.step, in_axes=(None, 0))

        def chunk(d, a):
            d = d.replace(ctrl=a)
            return jax.lax.fori_loop(0, hold, lambda _, dd: mjx_step(mx, dd), d), None

    def rollout(d, acts):
        d, _ = jax.lax.scan(chunk, d, acts)
        return d.qpos

    acts = jnp.asarray(actions, dtype=jnp.float32)
    start = time.perf_counter()
    compiled = jax.jit(rollout).lower(batch, acts).compile()
    if impl == "warp":
        # Warp compiles (or loads from its cache) and loads its kernels at their first launch, not
        # in XLA's compile: one untimed run counts it as JIT time (measured on this CPU: the first
        # round 156 ms/step, the next 7 ms/step without it)
        jax.block_until_ready(compiled(batch, acts))
    compile_s = time.perf_counter() - start

    def run() -> tuple[float, int]:
        start = time.perf_counter()
        qpos = np.asarray(jax.block_until_ready(compiled(batch, acts)))
        return time.perf_counter() - start, int(np.sum(~np.all(np.isfinite(qpos), axis=1)))

    return Prepared(run, compile_s)


def gpu_available() -> bool:
    try:
        import jax

        return jax.default_backend() == "gpu"
    except Exception:  # noqa: BLE001 - no JAX, no GPU
        return False


def default_envs(engine: str) -> tuple[int, str]:
    if gpu_available():
        return 8192, "GPU found: 8,192 envs (the paper's batch)"
    if engine == "mujoco":
        return 256, "CPU: 256 envs on MuJoCo C (mujoco.batch, all cores)"
    return 64, f"CPU: {engine} runs a smaller batch of 64 envs (the paper's 8,192 need a GPU)"


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "mujoco": mujoco.__version__}
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        info["cpu"] = names[0] if names else platform.processor()
    except OSError:
        info["cpu"] = platform.processor()
    try:
        import jax

        info["jax"] = jax.__version__
        info["jax_backend"] = jax.default_backend()
        info["jax_devices"] = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001
        pass
    for pkg in ("mujoco_mjx", "warp"):
        try:
            from importlib.metadata import version

            info[pkg] = version("mujoco-mjx" if pkg == "mujoco_mjx" else "warp-lang")
        except Exception:  # noqa: BLE001
            pass
    return info


# ---------------------------------------------------------------------- driver and table
def _summary(values: list[float]) -> dict:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def run(config: SimBenchConfig, progress: Callable[[str], None] = print, params=None) -> dict:
    envs, why = (config.envs, f"{config.envs} envs (given)") if config.envs else default_envs(config.engine)
    progress(f"engine {config.engine}: {why}, {config.steps} steps, servo targets held {config.hold} steps, "
             f"{config.repeats} repeats")
    if config.engine == "warp":
        try:
            import warp  # noqa: F401
        except ImportError:
            raise UserError("--engine warp needs the warp-lang package: pip install warp-lang") from None
    models: list[tuple[str, mujoco.MjModel]] = [(v, variant_model(v, config.four_bar, params, config.five_bar))
                                                for v in config.variants]
    for path in config.model_xml:
        models.append((Path(path).name, mujoco.MjModel.from_xml_path(path)))
    prepared = []
    for name, model in models:
        actions = protocol_actions(model, config.steps, config.hold, envs, config.seed)
        progress(f"  {name}: nq {model.nq}, nv {model.nv}, {model.neq} equality constraints: preparing ...")
        if config.engine == "mujoco":
            prep = prepare_mujoco(model, actions, config.hold, config.nthreads)
        else:
            prep = prepare_mjx(model, actions, config.hold, impl="jax" if config.engine == "mjx" else "warp")
            progress(f"    compiled in {prep.compile_s:.1f} s")
        prepared.append(prep)
    # Interleave the repeats: drift in the machine's load then hits every variant alike.
    walls: list[list[float]] = [[] for _ in models]
    unstable = [0] * len(models)
    for rep in range(config.repeats):
        progress(f"  timing, round {rep + 1}/{config.repeats} ...")
        for k, prep in enumerate(prepared):
            wall, bad = prep.run()
            walls[k].append(wall)
            unstable[k] += bad
    rows = []
    for (name, model), prep, w, bad in zip(models, prepared, walls, unstable):
        us = [x / (config.steps * envs) * 1e6 for x in w]
        sps = [config.steps * envs / x for x in w]
        row = {"variant": name, "nq": model.nq, "nv": model.nv, "neq": model.neq, "us_per_step": _summary(us),
               "steps_per_s": _summary(sps), "compile_s": prep.compile_s, "unstable": bad}
        rows.append(row)
        progress(f"  {name}: {row['us_per_step']['median']:.3f} us/step, {row['steps_per_s']['median']:,.0f} steps/s"
                 + (f", compile {prep.compile_s:.1f} s" if prep.compile_s is not None else "")
                 + (f", UNSTABLE ({bad} divergences)" if bad else ""))
    base = next((r for r in rows if r["variant"] == "serial"), None)
    for r in rows:
        if base is not None:
            r["time_change_pct"] = 100.0 * (r["us_per_step"]["median"] / base["us_per_step"]["median"] - 1.0)
            r["steps_change_pct"] = 100.0 * (r["steps_per_s"]["median"] / base["steps_per_s"]["median"] - 1.0)
            if r["compile_s"] is not None and base["compile_s"]:
                r["compile_change_pct"] = 100.0 * (r["compile_s"] / base["compile_s"] - 1.0)
    return {"engine": config.engine, "envs": envs, "envs_note": why, "steps": config.steps, "hold": config.hold,
            "repeats": config.repeats, "seed": config.seed, "four_bar": config.four_bar,
            "five_bar": config.five_bar, "machine": machine(),
            "rows": rows}


def markdown(result: dict, with_paper: bool = True) -> str:
    rows = result["rows"]
    names = [r["variant"] for r in rows]
    head = "| | " + " | ".join(names) + " |\n|---|" + "---|" * len(names)
    def cell(r, key, fmt):
        s = r[key]
        return fmt.format(s["median"]) + f" [{fmt.format(s['min'])}-{fmt.format(s['max'])}]"
    def rel(r, key):
        return "—" if key not in r else f"{r[key]:+.1f}%"
    lines = [f"{result['engine']} engine, {result['envs']} envs x {result['steps']} steps, median [min-max] of "
             f"{result['repeats']} ({result['machine'].get('cpu', '?')}, {result['machine'].get('jax_backend', 'cpu')})",
             "", head]
    lines.append("| Time/step [us] | " + " | ".join(cell(r, "us_per_step", "{:.3f}") for r in rows) + " |")
    lines.append("| change vs serial | " + " | ".join(rel(r, "time_change_pct") for r in rows) + " |")
    lines.append("| Steps/s | " + " | ".join(cell(r, "steps_per_s", "{:,.0f}") for r in rows) + " |")
    lines.append("| change vs serial | " + " | ".join(rel(r, "steps_change_pct") for r in rows) + " |")
    if any(r["compile_s"] is not None for r in rows):
        lines.append("| JIT time [s] | " + " | ".join("—" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
                                                   for r in rows) + " |")
        lines.append("| change vs serial | " + " | ".join(rel(r, "compile_change_pct") for r in rows) + " |")
    if with_paper and all(n in PAPER for n in names):
        lines.append("| paper (MJX, RTX 4090), time/step | " + " | ".join(
            "0.52 us" if n == "serial" else f"+{PAPER[n][0]:.1f}%" for n in names) + " |")
        lines.append("| paper, JIT | " + " | ".join(
            "16.07 s" if n == "serial" else f"+{PAPER[n][1]:.1f}%" for n in names) + " |")
    return "\n".join(lines)


def write_outputs(result: dict, json_path: str | None, markdown_path: str | None) -> None:
    from bruce_rl.files import atomic_write

    if json_path:
        atomic_write(json_path, json.dumps(result, indent=2))
    if markdown_path:
        atomic_write(markdown_path, markdown(result) + "\n")


def parse_variants(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())
