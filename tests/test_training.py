"""Curriculum training: short runs on the CPU engines, checkpoints, kill -9 and resume, warm starts,
bad checkpoints and settings. Tiny networks and batches: the point is the machinery, not learning."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.config_io import from_dict, to_dict
from bruce_rl.files import UserError
from bruce_rl.training import checkpoint, curves
from bruce_rl.training.config import TrainConfig, apply_overrides, env_config
from bruce_rl.training.run import stage_env, train

TINY = ["ppo.num_envs=8", "ppo.unroll_length=10", "ppo.batch_size=8", "ppo.num_minibatches=2",
        "ppo.num_updates_per_batch=2", "ppo.policy_hidden=[16, 16]", "ppo.value_hidden=[16, 16]",
        "env.episode_steps=40", "eval_episodes=4", "video_seconds=0", "checkpoint_every_s=0"]
ITER = 8 * 2 * 10  # env steps per iteration of TINY


def tiny(*more: str) -> TrainConfig:
    return apply_overrides(TrainConfig(), TINY + list(more))


def _adam_count(state) -> int:
    """Adam's step count inside chain(clip, inject_hyperparams(adam))."""
    return int(np.asarray(state.optimizer_state[1].inner_state[0].count))


def _leaves(tree):
    return jax.tree_util.tree_leaves(jax.device_get(tree))


def test_a_killed_run_resumes_from_its_checkpoint_with_identical_state(tmp_path):
    """kill -9 mid-run, then --resume: the next iteration starts from exactly the checkpoint."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "bruce_rl.cli.main", "train", "--stage", "stand", "--run-dir", str(run)]
    for s in TINY + ["stand.max_steps=1000000", "stand.min_steps=1000000"]:
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})
    ckpts = run / "stand" / "checkpoints"
    deadline = time.time() + 480    # a loaded machine is slow to compile; an idle one breaks early
    while time.time() < deadline and proc.poll() is None:
        if len(list(ckpts.glob("step_*.json"))) >= 2:
            break
        time.sleep(0.5)
    assert proc.poll() is None, proc.stderr.read()
    assert len(list(ckpts.glob("step_*.json"))) >= 2, "the run wrote no two checkpoints within 480 s"
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    last = checkpoint.latest(ckpts)
    cfg = from_dict(TrainConfig, json.loads((run / "config.json").read_text()))  # what the run trains with
    assert cfg.ppo.num_envs == 8 and cfg.stages == ("stand",)
    env = stage_env(cfg, "stand")
    from bruce_rl.training.run import _learner

    learner = _learner(env, cfg.ppo)   # the one the resumed train() below uses: its iteration compiles once
    state, meta = checkpoint.load(last, learner.init(0))            # a valid checkpoint survived the kill
    steps = int(state.env_steps)
    assert steps > 0 and steps % ITER == 0 and meta["stage"] == "stand" and meta["git"]

    # what one more iteration from that checkpoint gives, computed here ...
    expected, _, _ = learner.iteration(learner.replicate(state),
                                       learner.reset_envs(jax.random.PRNGKey(cfg.ppo.seed + steps)))
    # ... and what the resumed run computes
    train(cfg, run, resume=True, steps=1, say=lambda _m: None)
    resumed, _ = checkpoint.load(checkpoint.latest(ckpts), learner.init(0))
    # the stage's clock goes on from the checkpoint's (the killed run's progress file had none)
    rows = curves.read_rows(run / "stand" / "metrics.csv")
    iteration_s = ITER / rows[-1]["steps_per_s"]
    assert rows[-1]["env_steps"] == steps + ITER and rows[-1]["wall_s"] >= meta["wall_s"] + iteration_s
    assert int(resumed.env_steps) == steps + ITER
    assert _adam_count(resumed) == _adam_count(state) + 2 * 2          # the optimiser continued, not restarted
    for a, b in zip(_leaves(learner.unreplicate(expected)), _leaves(resumed)):
        np.testing.assert_array_equal(a, b)
    # out of budget mid-stage: the policy as it stands is exported and evaluated, the stage stays open
    rec = json.loads((run / "progress.json").read_text())["stages"]["stand"]
    assert rec["status"] == "running" and rec["eval_steps"] == steps + ITER
    assert rec["eval"]["policy"]["episodes"] == 4 and rec["eval"]["zero_action"]["episodes"] == 4
    assert (run / "stand" / "policy" / "policy.msgpack").is_file() and (run / "stand" / "curves.png").is_file()


def test_two_stages_warm_start_with_optimiser_state_and_write_everything(tmp_path):
    run = tmp_path / "run"
    # the kicks stage's push curriculum grows at every iteration here (a window of 1, any survival),
    # then the randomisation curriculum, then the command curriculum, then the propelling assistant
    # falls by half at every iteration
    cfg = tiny("stages=[\"stand\", \"kicks\"]", f"stand.max_steps={ITER}", f"kicks.max_steps={5 * ITER}",
               "stand.min_steps=0", "kicks.min_steps=0", "eval_episodes=2", "video_seconds=0.1",
               "kicks.window=1", "kicks.kick_scale_survival=0", "kicks.kick_scale_step=0.5", "kicks.kick_scale_start=0.5",
               "kicks.command_scale_start=0.5", "kicks.command_scale_step=0.5", "kicks.command_scale_gain=-1",
               "kicks.assist_survival=0", "kicks.assist_step=0.5", "env.assist_gain=0.05",
               "kicks.randomization_scale_start=0.5", "kicks.randomization_scale_step=0.5",
               "ppo.symmetry_weight=0.5")
    logs = []
    result = train(cfg, run, say=logs.append)
    assert [result["stages"][s]["status"] for s in ("stand", "kicks")] == ["done", "done"]
    assert "step budget" in result["stages"]["stand"]["reason"]
    assert any("warm start from stand" in m for m in logs)
    template = _template(cfg)
    stand, _ = checkpoint.load(checkpoint.latest(run / "stand" / "checkpoints"), template)
    kicks, _ = checkpoint.load(checkpoint.latest(run / "kicks" / "checkpoints"), template)
    # kicks continued stand's Adam (5 iterations x 2 epochs x 2 minibatches on top of stand's 4)
    assert _adam_count(stand) == 4 and _adam_count(kicks) == 4 + 20
    # and its normaliser: it has seen stand's samples too
    count = lambda s: int(np.asarray(s.normalizer_params.count.lo))  # noqa: E731 (a UInt64)
    assert count(kicks) > count(stand) > 0
    for stage in ("stand", "kicks"):
        d = run / stage
        rows = (d / "metrics.csv").read_text().splitlines()
        assert len(rows) == 1 + result["stages"][stage]["steps"] // ITER
        assert "reward/feet_phase" in rows[0] and "diverged_total" in rows[0] and "steps_per_s" in rows[0]
        assert "loss/symmetry_loss" in rows[0]           # the mirror loss is on (ppo.symmetry_weight)
        assert "survival_standing" in rows[0] and "survival_gait" in rows[0]
        assert (d / "curves.png").stat().st_size > 1000
        assert (d / "policy" / "policy.json").is_file()
        ev = result["stages"][stage]["eval"]
        assert ev["policy"]["episodes"] == 2 and ev["zero_action"]["episodes"] == 2
    # the curriculums: the stand stage (none) at full scale; in kicks (a stage's first window is full
    # after its first iteration) the kicks grow, then (the kicks at full speed) the robots' randomisation,
    # then the commands widen, then the assist falls
    scales = {st: [tuple(float(r[k]) for k in ("kick_scale", "randomization_scale", "command_scale", "assist_scale"))
                   for r in curves.read_rows(run / st / "metrics.csv")] for st in ("stand", "kicks")}
    assert scales == {"stand": [(1.0, 1.0, 1.0, 1.0)],
                      "kicks": [(0.5, 0.5, 0.5, 1.0), (1.0, 0.5, 0.5, 1.0), (1.0, 1.0, 0.5, 1.0), (1.0, 1.0, 1.0, 1.0),
                                (1.0, 1.0, 1.0, 0.5)]}
    assert "kicks at" not in result["stages"]["kicks"]["reason"] and "assistant at 50%" in result["stages"]["kicks"]["reason"]
    assert "kicks at" not in result["stages"]["stand"]["reason"]
    # servos holding the nominal pose stand through a 0.8 s episode without kicks
    assert result["stages"]["stand"]["eval"]["zero_action"]["survival"] == 1.0
    assert (run / "kicks" / "video.mp4").stat().st_size > 1000
    # the stages are evaluated once training is over, so the budget goes to training
    order = [i for i, m in enumerate(logs) if m.startswith(("[stand] evaluating", "[kicks] advanced"))]
    assert [logs[i].split()[1] for i in order] == ["advanced", "evaluating"]
    assert not any("eval_pending" in result["stages"][s] for s in ("stand", "kicks"))
    # an evaluation left pending (a run killed before it) is done by the next --resume
    progress = json.loads((run / "progress.json").read_text())
    del progress["stages"]["stand"]["eval"]
    progress["stages"]["stand"]["eval_pending"] = True
    (run / "progress.json").write_text(json.dumps(progress))
    again = train(cfg, run, resume=True, say=lambda _m: None)
    assert again["stages"]["stand"]["eval"]["policy"]["episodes"] == 2
    assert "eval_pending" not in again["stages"]["stand"]
    assert any(p.name.startswith("events") for p in (run / "tb").iterdir())
    meta = json.loads((run / "kicks" / "policy" / "policy.json").read_text())
    assert meta["provenance"]["stage_steps"] == 5 * ITER and meta["actuators"][0] == "hip_yaw_r"
    # the report of the run draws each stage's curves as the run did (training/curves.py)
    from bruce_rl.evaluation.report import build_html

    page = build_html(run)
    assert page.count('alt="stand training curves"') == 1 and page.count('alt="kicks training curves"') == 1


_MJX_TRAINING = r"""
import json, sys
from pathlib import Path
import jax, numpy as np
sys.path.insert(0, sys.argv[1])
from test_training import ITER, _leaves, tiny
from bruce_rl.training import checkpoint
from bruce_rl.training.run import _learner, stage_env, train

cfg = tiny('stages=["stand"]', "engine=mjx", f"stand.max_steps={2 * ITER}", "stand.min_steps=0", "eval_episodes=0")
result = train(cfg, Path(sys.argv[2]), say=lambda _m: None)
out = {"status": result["stages"]["stand"]["status"]}
for engine in ("mjx", "mujoco"):
    # the learner train used (its cached instance: no second compile), from the seed's state
    learner = _learner(stage_env(cfg, "stand", engine), cfg.ppo)
    start = learner.init(cfg.ppo.seed)
    rts, _, stats = learner.iteration(learner.replicate(start), learner.reset_envs(jax.random.PRNGKey(0)))
    after = jax.device_get(learner.unreplicate(rts).params)
    out[engine] = {"delta": np.concatenate([(np.asarray(a) - np.asarray(b)).ravel()
                                            for a, b in zip(_leaves(after), _leaves(start.params))]).tolist(),
                   "reward_per_step": float(np.asarray(stats["reward_per_step"])[0])}
print(json.dumps(out))
"""


@pytest.mark.xdist_group("mjx-env")
def test_kick_levels_replace_the_stages_push_curriculum_in_training(tmp_path):
    """With ``env.disturbances.kick_level_*`` each environment's kicks grow with the kicks it
    survives (here 4 per environment and iteration, +0.05 each, none fatal at 0.05 m/s) and the
    stage's global push curriculum, which would jump 0.5 -> 1 after the first iteration, stays off."""
    cfg = tiny('stages=["kicks"]', f"kicks.max_steps={2 * ITER}", "kicks.min_steps=0", "eval_episodes=0",
               "kicks.window=1", "kicks.kick_scale_survival=0", "kicks.kick_scale_step=0.5", "kicks.kick_scale_start=0.5",
               "env.disturbances.kick_interval_steps=5", "env.disturbances.small_kicks=false",
               "env.disturbances.kick_speed_mps=[0.05, 0.05]",
               "env.disturbances.kick_level_up=0.05", "env.disturbances.kick_level_down=0.5")
    train(cfg, tmp_path / "run", say=lambda _m: None)
    rows = curves.read_rows(tmp_path / "run" / "kicks" / "metrics.csv")
    assert [r["falls"] for r in rows] == [0.0, 0.0]
    assert [r["kick_scale"] for r in rows] == pytest.approx([0.7, 0.9]) and [r["kick_level_full"] for r in rows] == [0, 0]


def test_mjx_trains_two_iterations_and_its_first_update_is_mujoco_cs(tmp_path):
    """Training over MJX: two iterations of a tiny run write a valid checkpoint; and its first
    update, from the same seeds, is MuJoCo C's within what float32 and MJX's solver leave: the
    same direction (cosine >= 0.99), norms within 15 %, reward per step within 2 % (measured:
    0.998, 5.7 % and 0.5 %). In its own process with XLA's backend optimisation off: MJX's
    training iteration then compiles in about half the time (docs/benchmarks.md, "Compile time")
    and two tiny iterations do not mind slower code."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"}
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-c", _MJX_TRAINING, str(Path(__file__).parent), str(run)], env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["status"] == "done"
    cfg = tiny('stages=["stand"]', "engine=mjx")
    state, meta = checkpoint.load(checkpoint.latest(run / "stand" / "checkpoints"), _template(cfg))
    assert meta["engine"] == "mjx" and int(state.env_steps) == 2 * ITER
    assert all(np.all(np.isfinite(x)) for x in _leaves(state.params))

    mjx, c = np.array(out["mjx"]["delta"]), np.array(out["mujoco"]["delta"])
    assert np.linalg.norm(c) > 1e-3                                   # it did learn something
    assert float(mjx @ c) / (np.linalg.norm(mjx) * np.linalg.norm(c)) >= 0.99
    assert np.linalg.norm(mjx - c) <= 0.15 * np.linalg.norm(c)
    assert out["mjx"]["reward_per_step"] == pytest.approx(out["mujoco"]["reward_per_step"], rel=0.02)


def test_survival_is_also_read_apart_for_standing_and_for_an_ordered_gait():
    """Two iterations of 1,000 steps, 40 % of them with a gait ordered, 5 falls of which 4 ordered:
    standing 1 fall in 1,200 steps, the gait 4 in 800; episodes of 1,000 steps."""
    from collections import deque

    from bruce_rl.training.run import _survival_per_order

    window = deque([{"steps": 1000, "falls": 2.0, "falls_gait": 2.0, "gait_share": 0.4},
                    {"steps": 1000, "falls": 3.0, "falls_gait": 2.0, "gait_share": 0.4}])
    got = _survival_per_order(window, 1000)
    assert got["survival_standing"] == pytest.approx(np.exp(-1000 / 1200))
    assert got["survival_gait"] == pytest.approx(np.exp(-4000 / 800))
    # a stage that never orders a gait has no gait survival; a window of older rows none at all
    alone = _survival_per_order(deque([{"steps": 1000, "falls": 0.0, "falls_gait": 0.0, "gait_share": 0.0}]), 1000)
    assert alone["survival_standing"] == 1.0 and np.isnan(alone["survival_gait"])
    assert all(np.isnan(v) for v in _survival_per_order(deque([{"steps": 1000, "falls": 1.0}]), 1000).values())


def test_the_tracking_gain_is_what_standing_still_would_not_earn():
    from bruce_rl.training.run import tracking_gain

    assert tracking_gain(0.6, 0.2) == pytest.approx(0.5)        # (0.6 - 0.2) / (1 - 0.2), by hand
    assert tracking_gain(0.2, 0.2) == 0.0 and tracking_gain(1.0, 0.2) == pytest.approx(1.0)
    assert tracking_gain(1.0, 1.0) == 0.0                      # zero commands only: nothing to follow


def _template(cfg):
    from bruce_rl.training.ppo import Learner

    return Learner(stage_env(cfg, "stand"), cfg.ppo).init(0)


def test_corrupt_or_mismatched_checkpoints_are_refused_clearly(tmp_path):
    cfg = tiny()
    template = _template(cfg)
    path = checkpoint.save(tmp_path, template, {"stage": "stand"})
    # corrupt: one byte changed
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / path.name).write_bytes(bytes(blob))
    (bad / path.with_suffix(".json").name).write_text(path.with_suffix(".json").read_text())
    with pytest.raises(UserError, match="corrupt"):
        checkpoint.load(bad / path.name, template)
    # mismatched: a checkpoint of another network size
    other = _template(tiny("ppo.policy_hidden=[32, 16]"))
    with pytest.raises(UserError, match=r"does not match this configuration.*shape"):
        checkpoint.load(path, other)
    # missing, and metadata that is not JSON
    with pytest.raises(UserError, match="not found"):
        checkpoint.load(tmp_path / "nothing.msgpack", template)
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(UserError, match="not valid JSON"):
        checkpoint.load(path, template)
    # the round trip itself restores every array
    good = checkpoint.save(tmp_path / "ok", template, {})
    restored, _ = checkpoint.load(good, template)
    assert flax.serialization.to_bytes(jax.device_get(restored)) == flax.serialization.to_bytes(jax.device_get(template))


def test_a_warm_start_opens_the_normaliser_to_the_new_stage():
    """Capped at K samples, the statistics of N samples weigh as K against the new stage's
    (Welford's merge, hand-computed); mean and std are unchanged by the cap itself, and an entry
    that was constant (std at Brax's floor) starts the new stage with unit std."""
    from brax.training.acme import running_statistics, specs

    from bruce_rl.training.ppo import forget_observations

    N, K, M = 100_000, 1_000, 500
    spec = specs.Array((2,), jnp.dtype("float32"))
    norm = running_statistics.init_state(spec)
    old = np.stack([np.zeros(N), np.random.default_rng(0).normal(0.0, 2.0, N)], axis=1).astype(np.float32)
    norm = running_statistics.update(norm, jnp.asarray(old))
    assert float(norm.std[0]) == pytest.approx(1e-6)   # a constant entry: Brax's floor
    capped = forget_observations(norm, K)
    assert int(capped.count.to_numpy()) == K
    np.testing.assert_allclose(np.sqrt(capped.summed_variance[1] / K), norm.std[1], rtol=1e-5)
    np.testing.assert_array_equal(capped.mean, norm.mean)
    assert float(capped.std[1]) == float(norm.std[1])
    # the constant entry opened: unit std, as K samples of unit variance (Welford's summed variance K)
    assert float(capped.std[0]) == 1.0 and float(capped.summed_variance[0]) == K
    new = np.ones((M, 2), np.float32)
    after = running_statistics.update(capped, jnp.asarray(new))
    # Welford's merge: K samples (mean 0, variance 1) and M samples of 1
    assert float(after.std[0]) == pytest.approx(np.sqrt((K + K * M / (K + M)) / (K + M)), rel=1e-4)
    assert float(after.mean[0]) == pytest.approx(M / (K + M), rel=1e-4)
    uncapped = running_statistics.update(forget_observations(norm, 0), jnp.asarray(new))
    assert int(forget_observations(norm, 0).count.to_numpy()) == N == int(forget_observations(norm, 2 * N).count.to_numpy())
    assert float(uncapped.std[0]) == pytest.approx(np.sqrt((N + N * M / (N + M)) / (N + M)), rel=1e-3)


def test_a_stage_can_reset_the_policys_action_std():
    """``<stage>.noise_std``: Brax's own action distribution of the warm-started policy has that
    std (scale), and the mean action is unchanged."""
    from brax.training.agents.ppo.losses import PPONetworkParams

    from bruce_rl.training.config import PPOConfig, StageGoal
    from bruce_rl.training.ppo import TrainingState, fresh_policy_tree, make_networks
    from bruce_rl.training.run import _warm_started

    cfg = PPOConfig(policy_hidden=(8,), value_hidden=(8,))
    net = make_networks(cfg, 6, 4, 3)
    tree = fresh_policy_tree(net, 6, 4)
    params = net.policy_network.init(jax.random.PRNGKey(0))
    obs = {"state": jnp.ones((2, 6)), "privileged_state": jnp.ones((2, 4))}

    def dist(p):
        return net.parametric_action_distribution.create_dist(net.policy_network.apply(tree["normalizer"], p, obs))

    assert float(dist(params).scale.mean()) == pytest.approx(cfg.init_noise_std, rel=1e-5)

    ts = TrainingState(params=PPONetworkParams(policy=params, value={}), optimizer_state=(),
                       normalizer_params=tree["normalizer"], key=jax.random.PRNGKey(0), env_steps=jnp.int32(7))
    kept = _warm_started(ts, cfg, StageGoal())
    reset = _warm_started(ts, cfg, StageGoal(noise_std=0.1))
    np.testing.assert_allclose(np.asarray(dist(kept.params.policy).scale), cfg.init_noise_std, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(dist(reset.params.policy).scale), 0.1, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(dist(reset.params.policy).loc), np.asarray(dist(params).loc))
    assert int(reset.env_steps) == 0


def test_a_gaussian_checkpoint_warm_starts_a_gsde_run_with_its_mean_and_std(tmp_path):
    """``--init-from`` a Gaussian run's checkpoint with ``ppo.exploration=sde``: the checkpoint is
    read (``run._warm_state``) into the gSDE learner's state with the same mean action, the same
    std on every action, value, normaliser and learning rate; a gSDE checkpoint is read as it is."""
    from bruce_rl.training.ppo import Learner, with_noise_std
    from bruce_rl.training.run import _warm_state

    cfg = tiny()
    env = stage_env(cfg, "stand")
    gauss = Learner(env, cfg.ppo)
    ts = gauss.init(0)
    ts = ts.replace(params=ts.params.replace(policy=with_noise_std(ts.params.policy, 0.02)))
    opt = ts.optimizer_state
    ts = ts.replace(optimizer_state=(opt[0], opt[1]._replace(hyperparams={**opt[1].hyperparams, "learning_rate": 7e-5})))
    path = checkpoint.save(tmp_path / "g", ts, {"stage": "stand"})
    sde_cfg = tiny("ppo.exploration=sde")
    learner = Learner(env, sde_cfg.ppo)
    got, _ = _warm_state(path, learner.init(1), learner)
    obs = {"state": jax.random.normal(jax.random.PRNGKey(2), (5, env.observation_size))}
    mean0, _ = gauss.network.policy_network.apply(ts.normalizer_params, ts.params.policy, obs)
    mean1, std1 = learner.network.policy_network.apply(got.normalizer_params, got.params.policy, obs)
    np.testing.assert_allclose(np.asarray(mean1), np.asarray(mean0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(std1), 0.02, rtol=1e-4)
    for a, b in zip(_leaves(got.params.value), _leaves(ts.params.value)):
        np.testing.assert_array_equal(a, b)
    assert float(got.optimizer_state[1].hyperparams["learning_rate"]) == pytest.approx(7e-5)
    again, _ = _warm_state(checkpoint.save(tmp_path / "s", got, {"stage": "stand"}), learner.init(3), learner)
    for a, b in zip(_leaves(again.params.policy), _leaves(got.params.policy)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(UserError, match="ppo.distribution=normal"):
        apply_overrides(TrainConfig(), ["ppo.exploration=sde", "ppo.distribution=tanh_normal"])
    with pytest.raises(UserError, match="gaussian or sde"):
        apply_overrides(TrainConfig(), ["ppo.exploration=gsde"])


def test_a_policy_without_the_command_clock_products_warm_starts_one_with_them_acting_as_before(tmp_path):
    """``--init-from`` a checkpoint whose observation lacked ``env.clock_command``'s entries: the
    policy reads them with zero weights, so on any observation it acts as the old policy did on
    the same observation without them; their normaliser entries have mean 0 and std 1. Both with
    the Gaussian policy and turned into gSDE on the way."""
    from bruce_rl.training.ppo import Learner
    from bruce_rl.training.run import _warm_state

    old_env = stage_env(tiny(), "stand")
    old = Learner(old_env, tiny().ppo)
    ts = old.init(0)
    # a normaliser that has seen something (mean 0.1, std 2 on every entry)
    norm = ts.normalizer_params
    norm = norm.replace(mean={**norm.mean, "state": norm.mean["state"] + 0.1},
                        std={**norm.std, "state": norm.std["state"] * 2.0})
    ts = ts.replace(normalizer_params=norm)
    path = checkpoint.save(tmp_path, ts, {"stage": "stand"})
    for extra in ([], ["ppo.exploration=sde"]):
        cfg = tiny("env.clock_command=2", *extra)
        env = stage_env(cfg, "stand")
        learner = Learner(env, cfg.ppo)
        got, _ = _warm_state(path, learner.init(1), learner)
        new_cols = env.layout.columns("clock_command", env.cfg.history)
        assert env.observation_size == old_env.observation_size + len(new_cols) == old_env.observation_size + env.cfg.history * 12
        keep = np.setdiff1d(np.arange(env.observation_size), new_cols)
        obs = jax.random.normal(jax.random.PRNGKey(2), (6, env.observation_size))
        mean_new = learner.network.policy_network.apply(got.normalizer_params, got.params.policy, {"state": obs})[0]
        mean_old = old.network.policy_network.apply(ts.normalizer_params, ts.params.policy, {"state": obs[:, keep]})[0]
        np.testing.assert_allclose(np.asarray(mean_new), np.asarray(mean_old), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(got.normalizer_params.mean["state"])[new_cols], 0.0)
        np.testing.assert_array_equal(np.asarray(got.normalizer_params.std["state"])[new_cols], 1.0)
        np.testing.assert_allclose(np.asarray(got.normalizer_params.std["state"])[keep], 2.0, rtol=1e-6)
    with pytest.raises(UserError, match="observation settings it was trained with"):
        cfg = tiny("env.gyro=yaw")
        learner = Learner(stage_env(cfg, "stand"), cfg.ppo)
        _warm_state(path, learner.init(1), learner)


def test_a_policy_without_the_gait_trigger_warm_starts_one_with_it_moving_the_motors_as_before(tmp_path):
    """``--init-from`` a checkpoint of 16 actions into an environment with the gait trigger
    (``env.gait.trigger_hold_s``): the motors' means are the old policy's on every observation,
    the trigger's mean is ``ppo.trigger_init_mean`` whatever the observation, with std
    ``ppo.trigger_init_std``; a fresh learner starts its trigger there too. A checkpoint of
    another action count is refused."""
    from bruce_rl.training.ppo import Learner
    from bruce_rl.training.run import _warm_state

    old_env = stage_env(tiny(), "stand")
    old = Learner(old_env, tiny().ppo)
    ts = old.init(0)
    ts = ts.replace(params=ts.params.replace(policy=jax.tree_util.tree_map(lambda x: x + 0.05, ts.params.policy)))
    path = checkpoint.save(tmp_path, ts, {"stage": "stand"})
    cfg = tiny("env.gait.trigger_hold_s=0.6", "ppo.trigger_init_mean=-0.5", "ppo.trigger_init_std=0.25")
    learner = Learner(stage_env(cfg, "stand"), cfg.ppo)
    assert learner.env.action_size == old_env.action_size + 1 == 17
    obs = {"state": jax.random.normal(jax.random.PRNGKey(2), (6, old_env.observation_size))}
    for got in (_warm_state(path, learner.init(1), learner)[0], learner.init(1)):
        loc, std = learner.network.policy_network.apply(got.normalizer_params, got.params.policy, obs)
        np.testing.assert_allclose(np.asarray(loc[:, 16]), -0.5, atol=1e-7)
        np.testing.assert_allclose(np.asarray(std[:, 16]), 0.25, rtol=1e-5)
    warm = _warm_state(path, learner.init(1), learner)[0]
    loc_new = learner.network.policy_network.apply(warm.normalizer_params, warm.params.policy, obs)
    loc_old = old.network.policy_network.apply(ts.normalizer_params, ts.params.policy, obs)
    for new, before in zip(loc_new, loc_old):       # mean and std of the motors' 16 actions
        np.testing.assert_allclose(np.asarray(new[:, :16]), np.asarray(before), rtol=1e-6, atol=1e-7)
    with pytest.raises(UserError, match="trigger_hold_s it was trained with"):
        _warm_state(checkpoint.save(tmp_path / "t", warm, {"stage": "stand"}), old.init(1), old)


def test_a_held_trigger_std_stays_put_while_the_motors_std_is_learnt(tmp_path):
    """``ppo.trigger_std`` > 0: the trigger's std is set to it at the start (over
    ``ppo.trigger_init_std``) and no update moves it; the motors' stds are still learnt."""
    from bruce_rl.training.checkpoint import load_policy

    cfg = tiny('stages=["stand"]', f"stand.max_steps={2 * ITER}", "stand.min_steps=0", "eval_episodes=0",
               "env.gait.trigger_hold_s=0.6",
               "ppo.trigger_init_std=0.3", "ppo.trigger_std=0.2", "ppo.init_noise_std=0.05")
    train(cfg, tmp_path / "run", say=lambda _m: None)
    _, params, _ = load_policy(tmp_path / "run" / "stand" / "policy")
    std = np.exp(np.asarray(params[1]["params"]["std_logparam"]["log_value"]))   # (normaliser, policy)
    assert std.shape == (17,)
    assert std[16] == pytest.approx(0.2, rel=1e-6)
    assert np.max(np.abs(std[:16] - 0.05)) > 1e-4        # two updates moved the motors' stds
    with pytest.raises(UserError, match="trigger_std must be >= 0"):
        tiny("ppo.trigger_std=-0.1")


def test_the_trigger_loss_is_its_formula_and_teaches_the_trigger_to_fire_on_what_marks_a_push():
    """``ppo.trigger_supervision``'s loss: ``mean (mu_trigger - y)^2`` with y = +1 where the critic's
    push allowance runs; a few Adam steps on it make the trigger's mean positive exactly where the
    policy's observation carries the push's mark (here: its first entry above 1), also on unseen
    observations. And it is refused without a trigger or a push allowance to learn from."""
    from test_symmetry import adam_minimise

    from bruce_rl.env.locomotion import PRIVILEGED_SIZE, privileged_columns
    from bruce_rl.training.config import PPOConfig
    from bruce_rl.training.ppo import Learner, fresh_policy_tree, make_networks, trigger_loss, with_trigger

    n_obs = 6
    net = make_networks(PPOConfig(policy_hidden=(32, 32), value_hidden=(8,)), n_obs, PRIVILEGED_SIZE, 17)
    tree = fresh_policy_tree(net, n_obs, PRIVILEGED_SIZE)
    norm, params = tree["normalizer"], with_trigger(tree["policy"], -0.7, 0.3)   # mean -0.7 everywhere
    push = privileged_columns("gait")[0]

    def batch(seed, n=512):
        obs = np.asarray(jax.random.normal(jax.random.PRNGKey(seed), (n, n_obs)))
        pushed = obs[:, 0] > 1.0
        critic = np.zeros((n, PRIVILEGED_SIZE), np.float32)
        critic[:, push] = np.where(pushed, 0.5, 0.0)         # the allowance's time left / push_hold_s
        return {"state": jnp.asarray(obs), "privileged_state": jnp.asarray(critic)}, pushed

    data, pushed = batch(1)
    by_hand = np.mean(np.where(pushed, (-0.7 - 1.0) ** 2, (-0.7 + 1.0) ** 2))
    assert float(trigger_loss(net, params, norm, data)) == pytest.approx(by_hand, rel=1e-5)
    loss = jax.jit(lambda p: trigger_loss(net, p, norm, data))
    p = adam_minimise(loss, params, 3e-3, 400)
    fresh, fresh_pushed = batch(2)
    mu = np.asarray(net.policy_network.apply(norm, p, {"state": fresh["state"]})[0][:, -1])
    assert np.mean((mu > 0) == fresh_pushed) > 0.95 and fresh_pushed.mean() > 0.1
    env = stage_env(tiny(), "stand")
    with pytest.raises(UserError, match="trigger_supervision > 0 trains the gait trigger"):
        Learner(env, dataclasses.replace(tiny().ppo, trigger_supervision=1.0))   # no trigger in this env
    with pytest.raises(UserError, match="trigger_supervision must be >= 0"):
        tiny("ppo.trigger_supervision=-1")


def test_the_teacher_loss_pulls_the_zero_command_means_to_the_teachers_and_nothing_else(tmp_path):
    """``ppo.teacher_weight``'s loss: ``mean |mu(o) - mu_teacher(o')|^2`` over the zero-command
    samples only, ``o'`` the observation without the command x clock products for a teacher
    trained without them (computed here by deleting those columns by hand); Adam on it brings the
    student's means to the teacher's there; commanded samples do not count. Bad teachers are refused."""
    from test_symmetry import adam_minimise

    from bruce_rl.config_io import to_dict
    from bruce_rl.env.locomotion import PRIVILEGED_SIZE
    from bruce_rl.training.checkpoint import save_policy
    from bruce_rl.training.config import PPOConfig
    from bruce_rl.training.ppo import Teacher, fresh_policy_tree, make_networks, teacher_loss

    env = stage_env(tiny("env.clock_command=2"), "stand")
    n, h = env.observation_size, env.cfg.history
    products = env.layout.columns("clock_command", h)
    command = env.layout.columns("command", h)
    small = PPOConfig(policy_hidden=(32, 32), value_hidden=(8,))

    def policy_folder(path, n_obs, n_act, seed):
        net = make_networks(small, n_obs, PRIVILEGED_SIZE, n_act)
        tree = fresh_policy_tree(net, n_obs, PRIVILEGED_SIZE)
        params = net.policy_network.init(jax.random.PRNGKey(seed))
        save_policy(path, tree["normalizer"], params, {"ppo": to_dict(small), "observation_size": n_obs,
                                                      "privileged_size": PRIVILEGED_SIZE, "action_size": n_act})
        return net, tree["normalizer"], params

    t_net, t_norm, t_params = policy_folder(tmp_path / "teacher", n - len(products), env.action_size, 1)
    teacher = Teacher.load(str(tmp_path / "teacher"), env)
    net = make_networks(small, n, PRIVILEGED_SIZE, env.action_size)
    norm = fresh_policy_tree(net, n, PRIVILEGED_SIZE)["normalizer"]
    params = net.policy_network.init(jax.random.PRNGKey(2))

    obs = np.array(jax.random.normal(jax.random.PRNGKey(3), (256, n)))
    zero = np.arange(256) < 96
    obs[np.ix_(zero, command)] = 0.0
    data = {"state": jnp.asarray(obs)}
    mean = lambda nt, nm, p, o: np.asarray(nt.policy_network.apply(nm, p, {"state": jnp.asarray(o)})[0])  # noqa: E731
    gap = (mean(net, norm, params, obs) - mean(t_net, t_norm, t_params, np.delete(obs, products, axis=1))) ** 2
    by_hand = gap[zero].mean()
    assert float(teacher_loss(net, teacher, params, norm, data)) == pytest.approx(by_hand, rel=1e-5)
    moved = obs.copy()
    moved[~zero] += 5.0          # the commanded samples do not count
    assert float(teacher_loss(net, teacher, params, norm, {"state": jnp.asarray(moved)})) == pytest.approx(by_hand, rel=1e-5)
    p = adam_minimise(jax.jit(lambda q: teacher_loss(net, teacher, q, norm, data)), params, 3e-3, 300)
    assert float(teacher_loss(net, teacher, p, norm, data)) < 0.05 * by_hand

    policy_folder(tmp_path / "wrong", n - len(products), env.action_size + 1, 1)
    with pytest.raises(UserError, match="actions"):
        Teacher.load(str(tmp_path / "wrong"), env)
    with pytest.raises(UserError, match="no policy folder there"):
        Teacher.load(str(tmp_path / "nowhere"), env)
    with pytest.raises(UserError, match="teacher_weight > 0 needs ppo.teacher_policy"):
        tiny("ppo.teacher_weight=1")


def test_a_critic_without_the_tracked_velocity_resumes_with_it_valuing_as_before(tmp_path):
    """A checkpoint from before the critic's ``tracked_velocity`` (its input 3 entries shorter,
    saved by a learner of that size) resumes (``run._warm_state``) with the new entries' weights
    0: the value of any critic observation is the old critic's of it without them; the policy is
    unchanged. And the part holds the low-passed velocity the tracking terms read."""
    from bruce_rl.env.locomotion import PRIVILEGED, PRIVILEGED_SIZE
    from bruce_rl.training import ppo
    from bruce_rl.training.run import _warm_state

    cfg = tiny("env.reward_shape.tracking_filter_s=0.5")
    env = stage_env(cfg, "stand")
    learner = ppo.Learner(env, cfg.ppo)
    old = ppo.stored_template(learner, learner.init(0), False, env.observation_size, PRIVILEGED_SIZE - 3)
    old = old.replace(params=old.params.replace(value=jax.tree_util.tree_map(lambda x: x + 0.01, old.params.value)))
    path = checkpoint.save(tmp_path, old, {"stage": "stand"})
    got, _ = _warm_state(path, learner.init(1), learner)
    start = sum(n for name, n in PRIVILEGED[:-1])
    assert PRIVILEGED[-1] == ("tracked_velocity", 3) and start == PRIVILEGED_SIZE - 3
    crit = jax.random.normal(jax.random.PRNGKey(4), (5, PRIVILEGED_SIZE))
    obs = {"state": jnp.zeros((5, env.observation_size))}
    value = lambda ts, c: learner.network.value_network.apply(ts.normalizer_params, ts.params.value,  # noqa: E731
                                                              {**obs, "privileged_state": c})
    old_net = ppo.make_networks(cfg.ppo, env.observation_size, PRIVILEGED_SIZE - 3, env.action_size)
    want = old_net.value_network.apply(old.normalizer_params, old.params.value, {**obs, "privileged_state": crit[:, :start]})
    np.testing.assert_allclose(np.asarray(value(got, crit)), np.asarray(want), atol=1e-6)
    for a, b in zip(_leaves(got.params.policy), _leaves(old.params.policy)):
        np.testing.assert_array_equal(a, b)
    # the part: the tracking filter's state (vx, vy, yaw rate), 0 at rest and after a step the filter's
    step = jax.jit(env.step)
    s = env.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(s.privileged[start:]), 0.0)
    s = step(s, jnp.zeros(env.action_size))
    np.testing.assert_allclose(np.asarray(s.privileged[start:]), np.asarray(s.tracked), atol=1e-7)
    assert np.abs(np.asarray(s.tracked)).max() > 0


def test_settings_are_checked():
    with pytest.raises(UserError, match="unknown setting 'ppo.learnin_rate'"):
        apply_overrides(TrainConfig(), ["ppo.learnin_rate=1"])
    with pytest.raises(UserError, match="multiple of ppo.num_envs"):
        apply_overrides(TrainConfig(), ["ppo.num_envs=100"])
    with pytest.raises(UserError, match="unknown environment setting env.action_scal"):
        env_config(apply_overrides(TrainConfig(), ["env.action_scal=0.3"]), "stand")
    cfg = apply_overrides(TrainConfig(), ["env.randomization.com_offset_m=0.01", "kicks.max_steps=2e6"])
    assert env_config(cfg, "kicks").randomization.com_offset_m == 0.01 and cfg.kicks.max_steps == 2e6


def test_each_stage_is_defined_once_in_the_curriculum(tmp_path):
    """A stage's environment and goal come from one registry (training/curriculum.py); a run's
    settings override them by the stage's name, and a bad environment setting in a config file
    fails when the file is read, naming the stage and the key."""
    from bruce_rl.env.config import STAGES, stage
    from bruce_rl.training import config as tconfig
    from bruce_rl.training.curriculum import CURRICULUM

    assert tuple(CURRICULUM) == STAGES == TrainConfig().stages
    for name, s in CURRICULUM.items():
        assert s.env == stage(name) and TrainConfig().goal(name) == s.goal == getattr(TrainConfig(), name)
        assert env_config(TrainConfig(), name) == s.env
    assert CURRICULUM["walk"].goal.tracking > 0 and CURRICULUM["stand"].goal.tracking == 0
    cfg = apply_overrides(TrainConfig(), ["walk.max_steps=1e6", "env.terrain=flat"])
    assert cfg.goal("walk").max_steps == 1e6 and cfg.goal("stand") == CURRICULUM["stand"].goal
    assert env_config(cfg, "walk").terrain == "flat" and env_config(cfg, "walk").reward_shape.tracking_sigma == 0.1
    with pytest.raises(UserError, match="unknown stage 'jump'"):
        TrainConfig().goal("jump")
    # a run's config.json round-trips, and one with a typo is refused as it is read
    path = tmp_path / "config.json"
    path.write_text(json.dumps(to_dict(cfg)))
    assert tconfig.load(path, []) == cfg
    path.write_text(json.dumps({**to_dict(cfg), "env": {"reward_scales.feet_phse": 3}}))
    with pytest.raises(UserError, match="stage stand: unknown environment setting env.reward_scales.feet_phse"):
        tconfig.load(path, [])
    # a nested group in a config file overrides only the keys it names: the walk stage keeps its own
    # feet-phase weight (3) and tracking sigma (0.1), not the paper's defaults (1 and 0.25), and a
    # --set on top of the file merges into the same group
    path.write_text(json.dumps({"env": {"reward_scales": {"tracking_lin_vel": 3.0},
                                        "reward_shape": {"tracking_filter_s": 0.5}}}))
    walk = env_config(tconfig.load(path, ["env.reward_scales.capture_point=2.0"]), "walk")
    assert (walk.reward_scales.tracking_lin_vel, walk.reward_scales.capture_point) == (3.0, 2.0)
    assert (walk.reward_scales.feet_phase, walk.reward_scales.swing_load) == (3.0, 5.0)
    assert (walk.reward_shape.tracking_filter_s, walk.reward_shape.tracking_sigma) == (0.5, 0.1)
    # ... and so does a stage's goal: the walk stage keeps its own budget and criterion
    path.write_text(json.dumps({"walk": {"kick_scale_start": 1.0}}))
    goal = tconfig.load(path, []).goal("walk")
    assert goal.kick_scale_start == 1.0 and goal == dataclasses.replace(CURRICULUM["walk"].goal, kick_scale_start=1.0)
    path.write_text(json.dumps({"env": {"reward_scales": {"feet_phse": 3}}}))
    with pytest.raises(UserError, match="unknown environment setting env.reward_scales.feet_phse"):
        tconfig.load(path, [])


def test_the_robot_model_is_one_setting_away_and_recorded_with_the_environment():
    """``--set env.model.mechanisms=none`` trains on the serial robot: the stage's environment
    simulates it (no equality constraint, motors on tendons), and its config (the policy's
    metadata) says so; a bad name is refused by name."""
    import mujoco

    serial = stage_env(apply_overrides(TrainConfig(), ["env.model.mechanisms=none"]), "stand")
    closed = stage_env(TrainConfig(), "stand")
    assert serial.model.neq == 0 and closed.model.neq > 0
    assert serial.model.actuator_trntype[serial.model.actuator("hip_motor1_r").id] == mujoco.mjtTrn.mjTRN_TENDON
    assert to_dict(serial.cfg)["model"] == {"mechanisms": "none", "four_bar": "loop", "five_bar": "loop",
                                            "joint_friction": True, "sole_extension_m": 0.0}
    poly = stage_env(apply_overrides(TrainConfig(), ["env.model.four_bar=poly"]), "stand")
    connects = lambda m: int(np.sum(m.eq_type == mujoco.mjtEq.mjEQ_CONNECT))  # noqa: E731
    assert connects(poly.model) == connects(closed.model) - 2   # each four-bar: a coupling, not a point
    with pytest.raises(UserError, match="unknown mechanism 'hip'"):
        env_config(apply_overrides(TrainConfig(), ["env.model.mechanisms=hip"]), "stand")


def test_training_wheels_train_longer_soles_and_come_off_wherever_the_policy_runs():
    """``env.model.sole_extension_m`` trains on longer soles (the capsule's half-length grows by it)
    and the policy's metadata records it, but a trained policy's environment (evaluation, play,
    deployment) is BRUCE's own sole."""
    from bruce_rl.model.params import OG_BRUCE
    from bruce_rl.policy.trained import TrainedPolicy

    cfg = apply_overrides(TrainConfig(), ["env.model.sole_extension_m=0.03"])
    assert stage_env(cfg, "stand").model.geom("foot_l").size[1] == pytest.approx(OG_BRUCE.foot_half_length + 0.03)
    meta = {"env": to_dict(env_config(cfg, "stand"))}
    assert meta["env"]["model"]["sole_extension_m"] == 0.03
    assert TrainedPolicy(None, None, None, meta).env_config.model.sole_extension_m == 0.0


def test_the_propelling_assistant_pulls_along_the_heading_and_comes_off_wherever_the_policy_runs():
    """``env.assist_gain`` g: the base's velocity along its heading moves g of the way to the
    commanded vx; its sideways velocity and every other dof are left alone. Hand-computed: heading
    yaw 90 deg (the base faces world +y), velocity (0.3, 0.1) m/s, command 0.2, g 0.25: the gap along
    +y is 0.2 - 0.1 = 0.1, so y gains 0.025 and x keeps 0.3."""
    from bruce_rl.engines.base import PhysicsState
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.policy.trained import TrainedPolicy

    cfg = apply_overrides(TrainConfig(), ["env.assist_gain=0.25"])
    env = LocomotionEnv.from_config(env_config(cfg, "stand"))
    m = env.model
    qpos = np.array(m.qpos0, np.float32)
    qpos[env.base_qadr + 3:env.base_qadr + 7] = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]   # yaw 90 deg
    qvel = np.zeros(m.nv, np.float32)
    qvel[env.base_dadr:env.base_dadr + 6] = [0.3, 0.1, 0.0, 0.0, 0.0, 0.5]
    ps = PhysicsState(jnp.asarray(qpos), jnp.asarray(qvel), jnp.zeros(m.na), jnp.zeros(m.nv), jnp.zeros(()),
                      jnp.zeros(m.nsensordata), jnp.zeros((), bool))
    out = np.asarray(env.assisted(ps, jnp.asarray([0.2, 0.0, 0.0])).qvel)
    np.testing.assert_allclose(out[env.base_dadr:env.base_dadr + 2], [0.3, 0.125], atol=1e-6)
    np.testing.assert_array_equal(np.delete(out, [env.base_dadr, env.base_dadr + 1]),
                                  np.delete(qvel, [env.base_dadr, env.base_dadr + 1]))
    with pytest.raises(UserError, match="assist_gain"):
        env_config(apply_overrides(TrainConfig(), ["env.assist_gain=2"]), "stand")
    meta = {"env": to_dict(env_config(cfg, "stand"))}
    assert meta["env"]["assist_gain"] == 0.25 and TrainedPolicy(None, None, None, meta).env_config.assist_gain == 0.0
    # nor do the kick levels of a push curriculum per environment
    levels = env_config(apply_overrides(TrainConfig(), ["env.disturbances.kick_level_up=0.01",
                                                        "env.disturbances.kick_level_down=0.2"]), "kicks")
    assert levels.disturbances.kick_levels
    assert not TrainedPolicy(None, None, None, {"env": to_dict(levels)}).env_config.disturbances.kick_levels


@pytest.mark.parametrize("argv,needle", [
    (["--run-dir", "{run}", "--steps", "1"], "--resume"),                       # a second run in the same folder
    (["--run-dir", "{none}", "--resume"], "holds no run"),
    (["--stage", "jump", "--run-dir", "{x}"], "jump"),
    (["--run-dir", "{x}", "--set", "env.gyro_axes=xyz"], "gyro_axes"),
    (["--run-dir", "{x}", "--set", "env.gyro=xy"], "gyro"),
    (["--run-dir", "{x}", "--init-from", "{none}/step_1.msgpack"], "--init-from"),
    (["--run-dir", "{run}", "--resume", "--engine", "mjx"], "--engine"),
    (["--run-dir", "{run}", "--resume", "--stage", "walk"], "--stage"),
    (["--run-dir", "{x}", "--process-id", "1"], "--process-id"),                   # hosts without a coordinator
    (["--run-dir", "{x}", "--coordinator", "127.0.0.1:1", "--process-id", "0"], "--num-processes"),
    (["--run-dir", "{x}", "--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
     "--process-id"),
    (["--run-dir", "{x}", "--minutes", "1", "--coordinator", "127.0.0.1:1", "--num-processes", "2",
      "--process-id", "0"], "--steps"),
])
def test_cli_refuses_bad_runs_naming_the_flag_and_writes_nothing(tmp_path, capsys, argv, needle):
    from bruce_rl.cli.main import main

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text("{}")
    paths = {k: str(tmp_path / k) for k in ("run", "none", "x")}
    assert main(["train", *(a.format(**paths) for a in argv)]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "none").exists()
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["config.json"]


def test_the_probe_reads_standing_as_standing_and_counts_falls():
    """``command_response`` (the walk stage's probe) against what the robots do: servos holding the
    nominal pose stand still whatever they are told (planar speed < 0.03 m/s, yaw rate < 0.1
    rad/s, no falls); every joint driven to +0.5 rad off its pose topples the robot within 4 s, which
    the probe counts as falls and leaves out of its reading."""
    from bruce_rl.training.run import probe_label
    from bruce_rl.training.survival import command_response

    env = stage_env(tiny(), "stand")
    half = jnp.arange(4)[:, None] >= 2            # the 2nd command's 2 episodes: the toppling action
    policy = lambda obs: jnp.where(half, 1.0, 0.0) * jnp.ones((obs.shape[0], env.action_size))  # noqa: E731
    stand, topple = command_response(env, jax.jit(policy), commands=((0.2, 0.0, 0.0), (0.0, 0.0, 0.5)), repeats=2)
    assert stand["falls"] == 0 and np.hypot(stand["vx"], stand["vy"]) < 0.03 and abs(stand["yaw_rate"]) < 0.1
    assert topple["falls"] == 2 and np.isnan(topple["vx"])
    assert [probe_label(c) for c in ((0.2, 0, 0), (0, -0.1, 0), (0, 0, 0.5), (0, 0, 0))] == \
        ["vx+0.2", "vy-0.1", "yaw+0.5", "zero"]
    with pytest.raises(ValueError, match="resample_steps"):
        command_response(env, policy, steps=env.cfg.commands.resample_steps + 1)


@pytest.mark.parametrize("name", sorted(p.name for p in (Path(__file__).parents[1] / "configs").glob("*.json")))
def test_every_committed_config_file_loads(name):
    """The files under ``configs/`` that docs/training.md's commands name are valid settings (a
    renamed or removed setting would make ``--config`` refuse them)."""
    from bruce_rl.training.config import load

    cfg = load(Path(__file__).parents[1] / "configs" / name, [])
    for stage in cfg.stages:
        assert env_config(cfg, stage).control_dt_s == pytest.approx(0.02)   # the paper's 50 Hz policy
