"""``bruce-rl bench compile``: where the JIT time of each model variant goes.

Three programs per variant (``sim.PAPER_VARIANTS``, the environment of ``EnvConfig`` with that
robot, built by ``LocomotionEnv.from_config``), each staged with ``jax.stages`` on abstract inputs
(nothing runs, no device buffers):

* ``step``: ``jit(vmap(env.step))``, one control step of ``envs`` environments;
* ``rollout``: a ``lax.scan`` of that step over ``unroll_length`` control steps (training's
  unroll, with the actions as an input instead of the policy);
* ``iteration``: one whole training iteration of ``training.ppo.Learner`` at a tiny PPO size: one
  minibatch, one epoch, ``envs`` environments (the programs' size does not depend on those counts:
  they are scan lengths and array shapes). It is two programs, the rollout (policy and physics)
  and the update (GAE, SGD, normaliser), reported summed and apart (``parts``).

For each: the time to trace (Python -> jaxpr; jit only, pmap stages it inside ``lower``), to lower
(jaxpr -> StableHLO, including the trace) and to compile (StableHLO -> executable, XLA), and the
size of the lowered program: characters of ``Lowered.as_text()``, its operations and the
characters of its constants (a constant captured from Python lands there and makes XLA's
compile longer).
"""

from __future__ import annotations

import dataclasses
import functools
import re
import time
from collections.abc import Callable

from bruce_rl.benchmarks import sim
from bruce_rl.engines import ENGINES
from bruce_rl.files import UserError

PROGRAMS = ("step", "rollout", "iteration")
#: an operation of the lowered module: ``%x = stablehlo.add ...``, ``stablehlo.return ...``,
#: ``func.func ...``, ``"stablehlo.case"(...)`` (a type such as ``!stablehlo.token`` is not one)
_OP = re.compile(r'^\s*(?:%[^=]*=\s*)?"?([a-z_]+\.[a-z_][a-z_0-9.]*)')


@dataclasses.dataclass(frozen=True)
class CompileBenchConfig:
    engine: str = "mujoco"
    envs: int | None = None              # None: sim.default_envs (8,192 on a GPU; 256 MuJoCo C, 64 MJX on a CPU)
    variants: tuple[str, ...] = sim.PAPER_VARIANTS
    programs: tuple[str, ...] = PROGRAMS
    unroll_length: int = 20              # PPOConfig's

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise UserError(f"--engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.envs is not None and self.envs < 1:
            raise UserError(f"--envs must be >= 1, got {self.envs}")
        if self.unroll_length < 1:
            raise UserError(f"--unroll-length must be >= 1, got {self.unroll_length}")
        if not self.variants:
            raise UserError(f"--variants is empty: give one or more of {', '.join(sim.PAPER_VARIANTS)}")
        for v in self.variants:
            if v not in sim.PAPER_VARIANTS:
                raise UserError(f"unknown variant {v!r}: choose from {', '.join(sim.PAPER_VARIANTS)}")
        if not self.programs:
            raise UserError(f"--only is empty: give one or more of {', '.join(PROGRAMS)}")
        for p in self.programs:
            if p not in PROGRAMS:
                raise UserError(f"--only: unknown program {p!r}: choose from {', '.join(PROGRAMS)}")


def program_size(text: str) -> dict:
    """Size of a lowered module's text: characters, operations, characters of its constants."""
    ops = constant_chars = 0
    for line in text.splitlines():
        m = _OP.match(line)
        if m:
            ops += 1
            if m.group(1) == "stablehlo.constant":
                constant_chars += len(line)
    return {"hlo_chars": len(text), "hlo_ops": ops, "hlo_constant_chars": constant_chars}


def stage(fn, args: tuple, jit: bool = True) -> dict:
    """Trace, lower and compile ``fn`` (a function, or a ``jax.pmap`` when ``jit`` is False) for
    the abstract ``args``; the seconds of each stage and the lowered program's size."""
    import jax

    t0 = time.perf_counter()
    if jit:
        traced = jax.jit(fn).trace(*args)
        trace_s = time.perf_counter() - t0
        lowered = traced.lower()
    else:                                # pmap has no separate trace stage
        trace_s = None
        lowered = fn.lower(*args)
    lower_s = time.perf_counter() - t0
    size = program_size(lowered.as_text())
    t1 = time.perf_counter()
    lowered.compile()
    compile_s = time.perf_counter() - t1
    return {"trace_s": trace_s, "lower_s": lower_s, "compile_s": compile_s, **size}


def tiny_ppo(envs: int, unroll_length: int):
    """Training's PPO settings with one rollout of every environment, one minibatch and one epoch."""
    from bruce_rl.training.config import PPOConfig

    return PPOConfig(num_envs=envs, unroll_length=unroll_length, batch_size=envs, num_minibatches=1,
                     num_updates_per_batch=1)


def programs(env, envs: int, unroll_length: int, wanted: tuple[str, ...]) -> dict[str, Callable[[], dict]]:
    """``name -> stager`` of each wanted program of ``env``: a call traces, lowers and compiles it
    (``stage``, or ``stage_iteration`` for the training iteration's two programs)."""
    import jax
    import jax.numpy as jnp

    f32 = jnp.float32
    out = {}
    step = jax.vmap(env.step)
    if "step" in wanted or "rollout" in wanted:
        state = jax.eval_shape(jax.vmap(env.reset), jax.ShapeDtypeStruct((envs, 2), jnp.uint32))
        action = jax.ShapeDtypeStruct((envs, env.action_size), f32)
        out["step"] = functools.partial(stage, step, (state, action))

        def rollout(state, actions):
            return jax.lax.scan(lambda s, a: (step(s, a), s.reward), state, actions)

        out["rollout"] = functools.partial(
            stage, rollout, (state, jax.ShapeDtypeStruct((unroll_length, envs, env.action_size), f32)))
    if "iteration" in wanted:
        from bruce_rl.training.ppo import Learner

        learner = Learner(env, tiny_ppo(envs, unroll_length))
        out["iteration"] = functools.partial(stage_iteration, learner.iteration_programs())
    return {name: out[name] for name in wanted}


def stage_iteration(parts: dict) -> dict:
    """The training iteration's two programs (``Learner.iteration_programs``: the rollout with the
    physics, the update) staged one after the other: their sums, and each under ``parts``."""
    staged = {name: stage(fn, args, jit=False) for name, (fn, args) in parts.items()}
    total = {k: sum(r[k] for r in staged.values()) for k in ("lower_s", "compile_s", "hlo_chars", "hlo_ops",
                                                             "hlo_constant_chars")}
    return {"trace_s": None, **total, "parts": staged}


def run(config: CompileBenchConfig, progress: Callable[[str], None] = print) -> dict:
    from bruce_rl.env.config import EnvConfig, ModelConfig
    from bruce_rl.env.locomotion import LocomotionEnv

    envs, why = (config.envs, f"{config.envs} envs (given)") if config.envs else sim.default_envs(config.engine)
    progress(f"engine {config.engine}: {why}; programs {', '.join(config.programs)} "
             f"(rollout and iteration: {config.unroll_length} control steps)")
    rows = []
    for variant in config.variants:   # --engine warp without Warp: make_engine's UserError, before any output
        env = LocomotionEnv.from_config(EnvConfig(model=ModelConfig(mechanisms=sim.variant_mechanisms(variant))),
                                        engine=config.engine)
        m = env.model
        row = {"variant": variant, "nq": m.nq, "nv": m.nv, "neq": m.neq}
        for name, staged in programs(env, envs, config.unroll_length, config.programs).items():
            progress(f"  {variant} / {name}: lowering and compiling ...")
            r = row[name] = staged()
            progress(f"  {variant} / {name}: lower {r['lower_s']:.1f} s"
                     + (f" (trace {r['trace_s']:.1f} s)" if r["trace_s"] is not None else "")
                     + f", compile {r['compile_s']:.1f} s; {r['hlo_chars']:,} HLO chars, {r['hlo_ops']:,} ops"
                     + "".join(f"; {k} {p['lower_s']:.1f} + {p['compile_s']:.1f} s" for k, p in r.get("parts", {}).items()))
        rows.append(row)
    return {"engine": config.engine, "envs": envs, "envs_note": why, "unroll_length": config.unroll_length,
            "programs": list(config.programs),
            "ppo": dataclasses.asdict(tiny_ppo(envs, config.unroll_length)) if "iteration" in config.programs else None,
            "machine": sim.machine(), "rows": rows}


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [f"{result['engine']} engine, {result['envs']} envs, rollout and iteration over {result['unroll_length']} "
             f"control steps ({m.get('cpu', '?')}, {m.get('jax_backend', 'cpu')}, jax {m.get('jax', '?')})", "",
             "| variant | program | trace [s] | lower [s] | compile [s] | HLO chars | HLO ops | constants [chars] |",
             "|---|---|---|---|---|---|---|---|"]
    for row in result["rows"]:
        for name in result["programs"]:
            r = row[name]
            trace = "—" if r["trace_s"] is None else f"{r['trace_s']:.1f}"
            lines.append(f"| {row['variant']} | {name} | {trace} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | "
                         f"{r['hlo_chars']:,} | {r['hlo_ops']:,} | {r['hlo_constant_chars']:,} |")
    return "\n".join(lines)
