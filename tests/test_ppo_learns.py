"""The project's PPO learner (``training.ppo.Learner``, Brax's loss, GAE, normaliser, adaptive KL)
learns a task small enough to learn in seconds, and does not when the policy gradient's sign is
flipped: a learner that "trains" without learning fails here.

The task, a 2-D point mass steered to the origin, is solved by hand: from x the best action
is a = -x / 0.5 clipped to [-1, 1] (one step of 0.5 a reaches the origin), so the optimum's
return is known and the zero action's is computable, independently of the learner.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.training import ppo
from bruce_rl.training.config import PPOConfig

STEPS = 10       # episode length
GAIN = 0.5       # x' = x + GAIN * clip(a, -1, 1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _State:
    x: jax.Array
    t: jax.Array
    key: jax.Array
    obs: jax.Array
    privileged: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    metrics: dict

    @property
    def step(self):   # the episode step, as LocomotionEnv's state has it
        return self.t


class PointMass:
    """The interface ``Learner`` uses of ``LocomotionEnv``: pure ``reset``/``step``, sizes, auto-reset."""

    observation_size = privileged_size = action_size = 2

    def _start(self, key, t=0):
        key, k = jax.random.split(key)
        x = jax.random.uniform(k, (2,), minval=-1.0, maxval=1.0)
        return x, key

    def _state(self, x, t, key, reward, done, truncated):
        m = {"fell": jnp.zeros(()), "diverged": jnp.zeros(()), "episode_length": t.astype(jnp.float32),
             "reward/distance": reward}
        return _State(x, t, key, x, x, reward, done, truncated, m)

    def reset(self, key):
        x, key = self._start(key)
        z = jnp.zeros(())
        return self._state(x, jnp.zeros((), jnp.int32), key, z, z, z)

    def step(self, s: _State, action):
        x = s.x + GAIN * jnp.clip(action, -1.0, 1.0)
        reward = -jnp.linalg.norm(x)
        t = s.t + 1
        done = t >= STEPS
        x0, key = self._start(s.key)
        x = jnp.where(done, x0, x)
        f = jnp.float32
        return self._state(x, jnp.where(done, 0, t), key, reward, done.astype(f), done.astype(f))


CFG = PPOConfig(num_envs=32, unroll_length=STEPS, batch_size=32, num_minibatches=4, num_updates_per_batch=4,
                policy_hidden=(32, 32), value_hidden=(32, 32), init_noise_std=0.5, learning_rate=3e-3,
                learning_rate_schedule="NONE", seed=0)
ITERATIONS = 25


def _evaluate(learner, ts, episodes=256) -> float:
    """Mean return of the deterministic policy (its mean action) over fresh episodes."""
    act = jax.jit(ppo.deterministic_policy(learner.network, (ts.normalizer_params, ts.params.policy)))
    env = PointMass()
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(7), episodes))
    total = jnp.zeros(episodes)
    for _ in range(STEPS):
        s = jax.vmap(env.step)(s, act(s.obs))
        total = total + s.reward
    return float(total.mean())


def _train(flip: bool, monkeypatch, cfg: PPOConfig = CFG) -> tuple[float, float]:
    if flip:
        original = ppo.ppo_losses.compute_ppo_loss

        def flipped(*args, **kwargs):
            total, metrics = original(*args, **kwargs)
            return total - 2.0 * metrics["policy_loss"], metrics   # the surrogate's gradient, reversed

        monkeypatch.setattr(ppo.ppo_losses, "compute_ppo_loss", flipped)
    learner = ppo.Learner(PointMass(), cfg)
    ts = learner.init(cfg.seed)
    before = _evaluate(learner, ts)
    rts = learner.replicate(ts)
    env_state = learner.reset_envs(jax.random.PRNGKey(1))
    for _ in range(ITERATIONS):
        rts, env_state, _ = learner.iteration(rts, env_state)
    return before, _evaluate(learner, learner.unreplicate(rts))


def _zero_action_return(episodes=100_000) -> float:
    """Never moving: every step costs |x0| with x0 uniform in the square."""
    x = np.random.default_rng(0).uniform(-1, 1, (episodes, 2))
    return -STEPS * float(np.linalg.norm(x, axis=1).mean())        # -10 x 0.765 = -7.65


def _optimal_return(episodes=100_000) -> float:
    """One step reaches the origin when |x_i| <= GAIN in both axes; else the clipped steps."""
    x = np.random.default_rng(0).uniform(-1, 1, (episodes, 2))
    total = np.zeros(episodes)
    for _ in range(STEPS):
        x = x + GAIN * np.clip(-x / GAIN, -1, 1)
        total -= np.linalg.norm(x, axis=1)
    return float(total.mean())


def test_ppo_learns_the_point_mass_and_fails_with_the_gradient_reversed(monkeypatch):
    zero, best = _zero_action_return(), _optimal_return()
    before, after = _train(False, monkeypatch)
    assert before == pytest.approx(zero, abs=0.5)         # the near-zero first policy does (almost) nothing
    # learned: at least 80 % of the way from doing nothing to the optimum
    assert after > zero + 0.8 * (best - zero), (before, after, zero, best)
    _, reversed_ = _train(True, monkeypatch)
    assert reversed_ < before, (before, reversed_)         # ascending the loss makes the policy worse


def test_held_exploration_noise_is_one_gaussian_draw_per_hold_and_the_learner_still_learns(monkeypatch):
    """``ppo.noise_hold_steps=5``: within each environment the standardised noise ``(a - mu) / std``
    of the sampled actions is one draw for steps 0-4 and another for 5-9, different across
    environments and standard normal across them; PPO on that data still solves the point mass."""
    from brax.training import acting

    cfg = dataclasses.replace(CFG, noise_hold_steps=5)
    learner = ppo.Learner(PointMass(), cfg)
    ts = learner.init(0)
    params = (ts.normalizer_params, ts.params.policy)
    mean = ppo.deterministic_policy(learner.network, params)

    def unroll(key):
        sample = ppo._per_env_sampling(learner.make_policy(params), cfg.num_envs, cfg.noise_hold_steps, key)
        state = learner.benv.reset(jax.random.split(key, cfg.num_envs))
        _, data = acting.generate_unroll(learner.benv, state, sample, key, STEPS, extra_fields=())
        return data

    data = jax.pmap(unroll, axis_name=ppo.AXIS)(jax.random.PRNGKey(3)[None])
    obs = data.observation[ppo.POLICY_KEY][0]                           # [T, envs, 2]
    assert np.array_equal(np.asarray(data.observation[ppo.STEP_KEY][0][:, 0]), np.arange(STEPS))
    noise = (np.asarray(data.extras["policy_extras"]["raw_action"][0]) - np.asarray(mean(obs))) / 0.5
    for a, b in ((0, 5), (5, 10)):
        np.testing.assert_allclose(noise[a:b], np.broadcast_to(noise[a], noise[a:b].shape), atol=1e-4)
    assert np.abs(noise[0] - noise[5]).min() > 1e-3 and np.abs(noise[0, 0] - noise[0, 1]).min() > 1e-3
    assert 0.7 < float(np.std(noise[[0, 5]])) < 1.3 and abs(float(np.mean(noise[[0, 5]]))) < 0.3
    zero, best = _zero_action_return(), _optimal_return()
    _, after = _train(False, monkeypatch, cfg)
    assert after > zero + 0.8 * (best - zero), (after, zero, best)


def _sde_unroll(cfg, seed=3):
    """One pmapped unroll of a fresh gSDE learner's exploring policy: (learner, params, data)."""
    from brax.training import acting

    learner = ppo.Learner(PointMass(), cfg)
    ts = learner.init(0)
    params = (ts.normalizer_params, ts.params.policy)

    def unroll(key):
        sample = ppo._sde_sampling(learner.network, params, cfg.num_envs, cfg.noise_hold_steps, key)
        state = learner.benv.reset(jax.random.split(key, cfg.num_envs))
        return acting.generate_unroll(learner.benv, state, sample, key, STEPS, extra_fields=())[1]

    return learner, params, jax.pmap(unroll, axis_name=ppo.AXIS)(jax.random.PRNGKey(seed)[None])


def test_state_dependent_noise_is_one_matrix_per_hold_and_gaussian_with_the_std_it_starts_from():
    """``ppo.exploration=sde``, a last hidden layer of 2 features and 2 actions, hold 5: in each
    environment the noise of steps 0-1 fixes the 2x2 matrix (noise = f @ theta), which then
    predicts the noise of steps 2-4 and not of 5-9; across environments the noise is normal with
    the initial std 0.5 (every sigma_ij 0.5, unit-norm features), and the log-probability the
    rollout records is scipy's normal log-density of the raw action at that std."""
    from scipy import stats

    cfg = dataclasses.replace(CFG, exploration="sde", noise_hold_steps=5, policy_hidden=(8, 2))
    learner, params, data = _sde_unroll(cfg)
    obs = data.observation[ppo.POLICY_KEY][0]                                        # [T, envs, 2]
    mean, std, feats, sigma = learner.network.policy_network.apply(*params, {ppo.POLICY_KEY: obs}, with_features=True)
    raw = np.asarray(data.extras["policy_extras"]["raw_action"][0])
    noise, feats = raw - np.asarray(mean), np.asarray(feats)
    np.testing.assert_allclose(np.asarray(std), 0.5, rtol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(feats, axis=-1), 1.0, rtol=1e-4)
    predicted_in, predicted_out = [], []
    for e in range(cfg.num_envs):
        theta = np.linalg.solve(feats[0:2, e], noise[0:2, e])                        # [features, actions]
        predicted_in.append(np.abs(feats[2:5, e] @ theta - noise[2:5, e]).max())
        predicted_out.append(np.abs(feats[5:10, e] @ theta - noise[5:10, e]).max())
    assert np.median(predicted_in) < 1e-3, np.median(predicted_in)
    assert np.median(predicted_out) > 0.05, np.median(predicted_out)
    z = noise[[0, 5]].ravel() / 0.5
    assert 0.7 < float(np.std(z)) < 1.3 and abs(float(np.mean(z))) < 0.3
    want = stats.norm.logpdf(raw[0], loc=np.asarray(mean[0]), scale=0.5).sum(-1)
    np.testing.assert_allclose(np.asarray(data.extras["policy_extras"]["log_prob"][0][0]), want, rtol=1e-4)


def test_a_gaussian_policy_becomes_gsde_with_its_mean_and_std_and_the_learner_learns_with_it(monkeypatch):
    """``ppo.gaussian_to_sde``: a Gaussian policy (std set to 0.3) read into gSDE acts with the same
    mean on any observation and explores with std 0.3 on every action; PPO with gSDE (noise matrix
    held 5 steps) solves the point mass."""
    gauss = ppo.Learner(PointMass(), CFG)
    ts = gauss.init(0)
    ts = ts.replace(params=ts.params.replace(policy=ppo.with_noise_std(ts.params.policy, 0.3)))
    cfg = dataclasses.replace(CFG, exploration="sde", noise_hold_steps=5)
    learner = ppo.Learner(PointMass(), cfg)
    new = ppo.gaussian_to_sde(learner, ts)
    obs = {ppo.POLICY_KEY: jax.random.normal(jax.random.PRNGKey(5), (64, 2)) * 3}
    mean0, std0 = gauss.network.policy_network.apply(ts.normalizer_params, ts.params.policy, obs)
    mean1, std1 = learner.network.policy_network.apply(new.normalizer_params, new.params.policy, obs)
    np.testing.assert_allclose(np.asarray(std0), 0.3, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(mean1), np.asarray(mean0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(std1), 0.3, rtol=1e-4)
    zero, best = _zero_action_return(), _optimal_return()
    _, after = _train(False, monkeypatch, cfg)
    assert after > zero + 0.8 * (best - zero), (after, zero, best)


@pytest.mark.parametrize("exploration", ["gaussian", "sde"])
def test_a_frozen_noise_std_stays_where_it_starts_while_the_mean_learns(exploration):
    """``ppo.learn_noise_std=false``: after 3 iterations the noise scale is bit-identical to its
    initial value while the mean's layers moved; learned (the default), the scale moves too."""
    moved = {}
    for learn in (False, True):
        cfg = dataclasses.replace(CFG, exploration=exploration, learn_noise_std=learn)
        learner = ppo.Learner(PointMass(), cfg)
        start = learner.init(0)
        rts, env_state = learner.replicate(start), learner.reset_envs(jax.random.PRNGKey(1))
        for _ in range(3):
            rts, env_state, _ = learner.iteration(rts, env_state)
        end = learner.unreplicate(rts).params.policy["params"]
        noise = "std_logparam" if exploration == "gaussian" else ppo.sde.PARAM
        moved[learn] = {k: float(np.abs(np.asarray(jax.tree_util.tree_leaves(end[k])[0])
                                        - np.asarray(jax.tree_util.tree_leaves(start.params.policy["params"][k])[0])).max())
                        for k in (noise, "Dense_0")}
    noise = "std_logparam" if exploration == "gaussian" else ppo.sde.PARAM
    assert moved[False][noise] == 0.0 and moved[False]["Dense_0"] > 1e-4, moved
    assert moved[True][noise] > 1e-4, moved


_TWO_DEVICES = r"""
import dataclasses, json, sys
import jax, numpy as np
sys.path.insert(0, sys.argv[1])
from test_ppo_learns import CFG, PointMass
from bruce_rl.training import ppo

assert len(jax.local_devices()) == 2, jax.local_devices()
# Brax's loss normalises the advantages over each device's own minibatch: with that on, 2 devices
# differ from 1 by about the update itself (measured: docs/training.md, "Devices")
cfg = dataclasses.replace(CFG, num_minibatches=1, num_updates_per_batch=2, normalize_advantage=False)
params = []
for devices in (jax.local_devices()[:1], jax.local_devices()):
    learner = ppo.Learner(PointMass(), cfg, devices=devices)
    start = learner.init(0)
    rts, env_state = learner.replicate(start), learner.reset_envs(jax.random.PRNGKey(1))
    for _ in range(2):
        rts, env_state, _ = learner.iteration(rts, env_state)
    params.append(jax.tree_util.tree_leaves(jax.device_get(learner.unreplicate(rts).params)))
moved = max(float(np.abs(a - b).max()) for a, b in zip(params[0], jax.tree_util.tree_leaves(start.params)))
print(json.dumps({"diff": max(float(np.abs(a - b).max()) for a, b in zip(*params)), "moved": moved}))
"""


def test_two_devices_make_the_update_one_device_makes_with_the_same_total_batch():
    """The learner over 2 (forced host) devices, 16 environments each, against 1 device with all 32:
    the same parameters after two iterations (the action noise drawn per environment, the gradients
    averaged over devices). Brax's loss normalises the advantages per device, so that is off here."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", _TWO_DEVICES, str(Path(__file__).parent)], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["moved"] > 1e-3, out                     # the parameters did change
    assert out["diff"] < 1e-5, out                      # float32 reduction order only


_HOST = r"""
import argparse, dataclasses, json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from test_ppo_learns import CFG, PointMass
from bruce_rl.training.cli import _join_hosts

pid = int(sys.argv[3])
args = argparse.Namespace(coordinator=sys.argv[2], num_processes=2, process_id=pid, minutes=None)
run_dir = _join_hosts(args, Path("run"))
import jax, numpy as np
from bruce_rl.training import ppo

cfg = dataclasses.replace(CFG, num_envs=16, batch_size=16, num_minibatches=1, num_updates_per_batch=2)
learner = ppo.Learner(PointMass(), cfg)
rts, env_state = learner.replicate(learner.init(0)), learner.reset_envs(jax.random.PRNGKey(1))
for _ in range(2):
    rts, env_state, stats = learner.iteration(rts, env_state)
leaves = jax.tree_util.tree_leaves(jax.device_get(learner.unreplicate(rts).params))
x0 = np.asarray(jax.device_get(env_state.pipeline_state.x.addressable_shards[0].data))
print(json.dumps({"run_dir": str(run_dir), "hosts": jax.process_count(), "devices": len(jax.devices()),
                  "params": [x.ravel()[:64].tolist() for x in leaves], "x0": x0.ravel().tolist(),
                  "episodes": float(np.asarray(stats["episodes"])[0])}))
"""


def test_two_hosts_train_one_policy_over_jax_distributed():
    """Two processes joined by ``train --coordinator`` (``jax.distributed``, gloo on CPU), 16
    environments each: both end with the same parameters (the gradients were averaged across
    them), each ran its own environments, and the episode count is the sum over both hosts."""
    import json
    import os
    import socket
    import subprocess
    import sys
    from pathlib import Path

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{s.getsockname()[1]}"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, "-c", _HOST, str(Path(__file__).parent), address, str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr[-3000:]
        outs.append(json.loads(stdout.strip().splitlines()[-1]))
    a, b = outs
    assert a["hosts"] == b["hosts"] == 2 and a["devices"] == 2
    assert a["run_dir"] == "run" and b["run_dir"] == str(Path("run") / "host1")
    assert a["params"] == b["params"]                                  # one policy, trained on both
    assert a["x0"] != b["x0"]                                          # each host its own environments
    # 2 iterations x 10 steps x 16 environments on each host, 10-step episodes: 32 ends per host and
    # iteration, summed over both
    assert a["episodes"] == b["episodes"] == 2 * 16
