"""``bench compile`` and ``bench gpu-check``: their measurements and refusals on tiny inputs (the
commands themselves run smoke-sized from docs/benchmarks.md in tests/test_docs_commands.py)."""

from __future__ import annotations

import pytest

from bruce_rl.benchmarks import compile as compile_bench
from bruce_rl.benchmarks import gpu_check, sim
from bruce_rl.cli.main import main
from bruce_rl.files import UserError

# A lowered module as jax 0.9 prints it: 2 functions, 2 returns, 2 constants, 1 add, 1 multiply,
# 1 call; types (!stablehlo.token), attributes and the module line are not operations.
MODULE = """module @jit_f attributes {mhlo.num_partitions = 1 : i32} {
  func.func public @main(%arg0: tensor<3xf32>, %arg1: !stablehlo.token) -> (tensor<3xf32> {jax.result_info = ""}) {
    %cst = stablehlo.constant dense<2.000000e+00> : tensor<f32>
    %0 = call @inner(%arg0) : (tensor<3xf32>) -> tensor<3xf32>
    %1 = stablehlo.multiply %0, %cst : tensor<3xf32>
    return %1 : tensor<3xf32>
  }
  func.func private @inner(%arg0: tensor<3xf32>) -> tensor<3xf32> {
    %c = stablehlo.constant dense<[1, 2, 3]> : tensor<3xi32>
    %0 = stablehlo.add %arg0, %arg0 : tensor<3xf32>
    return %0 : tensor<3xf32>
  }
}"""


def test_program_size_counts_operations_and_constants():
    size = compile_bench.program_size(MODULE)
    # func.func x2, stablehlo.constant x2, multiply, add (call and return are printed bare)
    assert size["hlo_ops"] == 6
    constants = [line for line in MODULE.splitlines() if "stablehlo.constant" in line]
    assert size["hlo_constant_chars"] == sum(map(len, constants))
    assert size["hlo_chars"] == len(MODULE)


def test_stage_times_each_stage_of_a_real_program():
    import jax
    import jax.numpy as jnp

    arg = jax.ShapeDtypeStruct((8,), jnp.float32)
    def unrolled(x, n=20):     # a loop unrolled in Python: a longer program than one pass of it
        for _ in range(n):
            x = jnp.sin(x) * 2.0
        return x

    small = compile_bench.stage(lambda x: unrolled(x, 1), (arg,))
    big = compile_bench.stage(unrolled, (arg,))
    for r in (small, big):
        assert 0 <= r["trace_s"] <= r["lower_s"] and r["compile_s"] > 0
    assert big["hlo_ops"] >= small["hlo_ops"] + 19 * 2 and big["hlo_chars"] > small["hlo_chars"]
    pm = compile_bench.stage(jax.pmap(lambda x: x + 1.0), (jax.ShapeDtypeStruct((1, 8), jnp.float32),), jit=False)
    assert pm["trace_s"] is None and pm["compile_s"] > 0 and pm["hlo_ops"] > 0


def test_tiny_ppo_is_one_rollout_of_every_env():
    ppo = compile_bench.tiny_ppo(6, 20)
    assert ppo.num_envs == 6 and ppo.batch_size * ppo.num_minibatches == 6 and ppo.num_updates_per_batch == 1
    assert ppo.steps_per_iteration == 6 * 20


@pytest.mark.parametrize("kwargs,needle", [
    (dict(engine="bullet"), "--engine"),
    (dict(variants=("serial", "hip")), "unknown variant"),
    (dict(programs=("step", "reset")), "unknown program"),
    (dict(envs=0), "--envs"),
])
def test_bad_compile_configs_are_refused(kwargs, needle):
    with pytest.raises(UserError, match=needle):
        compile_bench.CompileBenchConfig(**kwargs)


def test_compile_refuses_before_writing(tmp_path, capsys):
    out = tmp_path / "c.json"
    assert main(["bench", "compile", "--only", "step,reset", "--json", str(out)]) == 2
    assert "unknown program 'reset'" in capsys.readouterr().err and not out.exists()


# ---------------------------------------------------------------------- gpu-check
def test_training_speed_leaves_the_compiling_iteration_out():
    n = 1000
    rows = [{"env_steps": n, "wall_s": 40.0, "steps_per_s": n / 30.0},     # 30 s: compile + one iteration
            {"env_steps": 2 * n, "wall_s": 41.0, "steps_per_s": n / 1.0},
            {"env_steps": 3 * n, "wall_s": 43.0, "steps_per_s": n / 2.0},
            {"env_steps": 4 * n, "wall_s": 44.0, "steps_per_s": n / 1.0}]
    s = gpu_check.training_speed(rows, n)
    assert s["iterations"] == 4 and s["env_steps"] == 4 * n
    assert s["first_iteration_s"] == pytest.approx(30.0)
    assert s["steps_per_s_median"] == pytest.approx(1000.0)          # of 1000, 500, 1000
    assert s["steps_per_s_overall"] == pytest.approx(3 * n / 4.0)    # 3 iterations in 44 - 40 s
    one = gpu_check.training_speed(rows[:1], n)
    assert one["steps_per_s_median"] is None and one["steps_per_s_overall"] is None


def test_gpu_check_settings_reach_the_training_config():
    from bruce_rl.training import config as tconfig

    c = gpu_check.GpuCheckConfig(train_envs=64, stages=("stand",), settings=("ppo.learning_rate=1e-4",))
    cfg = tconfig.load(None, c.train_settings())
    assert cfg.engine == "mjx" and cfg.stages == ("stand",) and cfg.eval_episodes == 0 and cfg.video_seconds == 0
    assert cfg.ppo.num_envs == 64 and cfg.ppo.learning_rate == 1e-4
    # training's default two rollouts of every environment per iteration
    default = tconfig.PPOConfig()
    assert (cfg.ppo.batch_size * cfg.ppo.num_minibatches / cfg.ppo.num_envs
            == default.batch_size * default.num_minibatches / default.num_envs)


@pytest.mark.parametrize("argv,needle", [
    (["--train-envs", "7"], "--train-envs must be an even"),
    (["--engines", "mujoco"], "is not checked here"),
    (["--steps", "15"], "multiple"),
    (["--set", "ppo.nonsense=1", "--envs", "4", "--train-envs", "4"], "nonsense"),
])
def test_gpu_check_refuses_bad_input_before_writing(tmp_path, capsys, argv, needle):
    out = tmp_path / "check"
    assert main(["bench", "gpu-check", "--out", str(out), *argv]) == 2
    assert needle in capsys.readouterr().err and not out.exists()


def test_gpu_check_refuses_a_used_folder_and_the_full_size_without_a_gpu(tmp_path, capsys):
    (tmp_path / "used" / "train").mkdir(parents=True)
    assert main(["bench", "gpu-check", "--out", str(tmp_path / "used")]) == 2
    assert "already holds a GPU check" in capsys.readouterr().err
    if not sim.gpu_available():
        assert main(["bench", "gpu-check", "--out", str(tmp_path / "new")]) == 2
        err = capsys.readouterr().err
        assert "no GPU here" in err and gpu_check.REDUCED in err and not (tmp_path / "new").exists()


def test_the_iteration_is_a_physics_rollout_and_an_update_without_host_callbacks():
    """JAX's disk cache skips programs with host callbacks: neither program has one; the physics
    (the MuJoCo C engine's FFI target) is in the rollout only, so the update is the robot's none."""
    import jax

    from bruce_rl.env.config import EnvConfig
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.training.ppo import Learner

    env = LocomotionEnv.from_config(EnvConfig())
    parts = Learner(env, compile_bench.tiny_ppo(2, 4)).iteration_programs()
    assert list(parts) == ["rollout", "update"]
    text = {name: fn.lower(*args).as_text() for name, (fn, args) in parts.items()}
    physics = env.engine._target
    assert physics in text["rollout"] and physics not in text["update"]
    assert "callback" not in text["rollout"] + text["update"]

    def fake(k):   # two tiny pmapped programs: the iteration's totals are their sums
        return jax.pmap(lambda x: x * k), (jax.ShapeDtypeStruct((1, 4), "float32"),)
    r = compile_bench.stage_iteration({"a": fake(2.0), "b": fake(3.0)})
    assert set(r["parts"]) == {"a", "b"} and r["trace_s"] is None
    for k in ("lower_s", "compile_s", "hlo_ops", "hlo_chars"):
        assert r[k] == pytest.approx(r["parts"]["a"][k] + r["parts"]["b"][k])
