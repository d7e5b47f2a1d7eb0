"""PPO from Brax (``brax.training.agents.ppo``) over the locomotion environment, one iteration at a time.

Brax's ``ppo.train`` runs its whole loop inside one call: it restores parameters but not the
optimiser state (brax issue #655), cannot stop on wall time and hands back no state to resume
from. So the loop is ours and every piece of the algorithm is Brax's: the networks
(``ppo_networks.make_ppo_networks``, asymmetric: the policy reads ``state``, the critic
``privileged_state``), the clipped-surrogate loss with GAE (``ppo_losses.compute_ppo_loss``), the
gradients (``gradients.loss_and_pgrad``), the adaptive-KL learning rate
(``ppo.optimizer.adaptive_kl_learning_rate``), the rollout (``acting.generate_unroll``) and
the observation normaliser (``running_statistics``). ``Learner.iteration`` is one Brax training
step (rollout, normaliser update, ``num_updates_per_batch`` epochs of minibatch SGD), pmapped
over the local devices like Brax's (``jax.distributed.initialize()`` before building the
learner extends it over hosts). Beyond Brax (and the paper), ``ppo.symmetry_weight`` adds a
mirror loss on the policy's mean (``symmetry_loss``), ``ppo.trigger_supervision`` a push
detector's loss on the gait trigger's mean (``trigger_loss``), ``ppo.teacher_weight`` an earlier
policy's zero-command means as targets (``teacher_loss``), ``ppo.noise_hold_steps`` holds the
exploration noise and ``ppo.exploration="sde"`` makes it state-dependent (``training/sde.py``).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import bruce_rl.engines.base  # noqa: F401, I001  (imports mjx, which brax imports too, without its warp notes)
import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import State as BraxState
from brax.training import acting, gradients
from brax.training.acme import specs
from brax.training.acme import running_statistics
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import optimizer as ppo_optimizer

from bruce_rl.files import UserError
from bruce_rl.env import symmetry
from bruce_rl.env.locomotion import LocomotionEnv, privileged_columns
from bruce_rl.model import ACTUATORS
from bruce_rl.training import sde
from bruce_rl.training.config import PPOConfig

AXIS = "devices"
POLICY_KEY, CRITIC_KEY = "state", "privileged_state"
STEP_KEY = "episode_step"


class BraxEnv:
    """The batched environment as Brax's acting functions expect it (``reset``, ``step`` -> State).
    ``with_step``: the observations also carry each environment's episode step (``STEP_KEY``), for
    exploration noise held over several steps (``_per_env_sampling``); no network reads it."""

    def __init__(self, env: LocomotionEnv, with_step: bool = False):
        self.env, self.with_step = env, with_step
        self._reset, self._step = jax.vmap(env.reset), jax.vmap(env.step)

    def wrap(self, s) -> BraxState:
        f = jnp.float32
        obs = {POLICY_KEY: s.obs, CRITIC_KEY: s.privileged, **({STEP_KEY: s.step} if self.with_step else {})}
        return BraxState(pipeline_state=s, obs=obs, reward=s.reward,
                         done=s.done.astype(f), metrics={},
                         info={"truncation": s.truncated.astype(f), "metrics": s.metrics})

    def reset(self, keys) -> BraxState:
        return self.wrap(self._reset(keys))

    def step(self, state: BraxState, action) -> BraxState:
        return self.wrap(self._step(state.pipeline_state, action))

    @property
    def observation_size(self) -> dict:
        return {POLICY_KEY: (self.env.observation_size,), CRITIC_KEY: (self.env.privileged_size,)}

    @property
    def action_size(self) -> int:
        return self.env.action_size


@flax.struct.dataclass
class TrainingState:
    """Everything a run needs to continue exactly: checkpointed whole."""

    params: ppo_losses.PPONetworkParams
    optimizer_state: optax.OptState
    normalizer_params: running_statistics.RunningStatisticsState
    key: jax.Array
    env_steps: jax.Array


def make_networks(cfg: PPOConfig, obs_size: int, privileged_size: int, action_size: int):
    preprocess = running_statistics.normalize if cfg.normalize_observations else (lambda x, _: x)
    # A near-zero last layer: the first policy is (almost) the zero action, the servos holding the
    # nominal pose, instead of random offsets of up to the whole action range.
    mean_init = {"scale": 0.01, "mode": "fan_in", "distribution": "uniform"}
    networks = ppo_networks.make_ppo_networks(
        {POLICY_KEY: (obs_size,), CRITIC_KEY: (privileged_size,)}, action_size,
        preprocess_observations_fn=preprocess,
        policy_hidden_layer_sizes=cfg.policy_hidden, value_hidden_layer_sizes=cfg.value_hidden,
        policy_obs_key=POLICY_KEY, value_obs_key=CRITIC_KEY, distribution_type=cfg.distribution,
        noise_std_type="log", init_noise_std=cfg.init_noise_std,
        mean_kernel_init_fn=jax.nn.initializers.variance_scaling, mean_kernel_init_kwargs=mean_init)
    if cfg.exploration == "sde":
        policy = sde.make_policy_network(
            action_size, obs_size, preprocess, cfg.policy_hidden, POLICY_KEY, cfg.init_noise_std,
            jax.nn.initializers.variance_scaling(**mean_init))
        networks = networks.replace(policy_network=policy)
    return networks


def obs_spec(obs_size: int, privileged_size: int) -> dict:
    return {POLICY_KEY: specs.Array((obs_size,), jnp.dtype("float32")),
            CRITIC_KEY: specs.Array((privileged_size,), jnp.dtype("float32"))}


def fresh_policy_tree(network, obs_size: int, privileged_size: int) -> dict:
    """An initial ``{"normalizer", "policy"}`` tree: the template a policy file is restored into."""
    return {"normalizer": running_statistics.init_state(obs_spec(obs_size, privileged_size)),
            "policy": network.policy_network.init(jax.random.PRNGKey(0))}


#: an observation entry whose std is below this was constant in the stage the normaliser saw
CONSTANT_STD = 1e-3


def forget_observations(norm: running_statistics.RunningStatisticsState, keep: int):
    """The observation normaliser for a warm start into a new stage: its sample count capped at
    ``keep`` (mean and std unchanged), and the entries the previous stage saw constant given
    unit std.

    Brax's statistics are a running mean over every sample seen, so after millions of balancing
    steps the walking stage's observations would move them only slowly. With the count capped,
    the new stage's own statistics weigh as much as the old after ``keep`` samples (Welford:
    ``summed_variance / count`` is the variance, so both scale together). An entry constant before
    (the command, 0 through the balancing stages; the gait clock, held there) has Brax's floor std
    of 1e-6: the walk stage's first rollout, made with the old statistics, fed the policy commands
    of ~1e5, and its first iteration's KL was 5e7-2e9. Unit std passes such an entry unscaled
    until the new stage's samples set its statistics.
    """
    from brax.training.types import UInt64

    count = _sample_count(norm)
    if keep > 0 and count > keep:
        scale = keep / count
        norm = norm.replace(count=UInt64(hi=0, lo=keep),
                            summed_variance=jax.tree_util.tree_map(lambda v: v * scale, norm.summed_variance))
        count = keep
    constant = jax.tree_util.tree_map(lambda std: std < CONSTANT_STD, norm.std)
    return norm.replace(
        summed_variance=jax.tree_util.tree_map(lambda c, v: jnp.where(c, float(count), v), constant,
                                               norm.summed_variance),
        std=jax.tree_util.tree_map(lambda c, std: jnp.where(c, 1.0, std), constant, norm.std))


def _sample_count(norm: running_statistics.RunningStatisticsState) -> int:
    """The samples the normaliser has seen (Brax keeps the count as a ``UInt64``)."""
    from brax.training.types import UInt64

    return int(np.asarray(norm.count.to_numpy() if isinstance(norm.count, UInt64) else norm.count))


def with_noise_std(policy_params: dict, std: float) -> dict:
    """The policy's parameters with its (learned) action std set to ``std`` (gSDE: every entry of
    its noise scale, so that each action's std is ``std``)."""
    if sde.PARAM in policy_params["params"]:
        return sde.with_std(policy_params, std)
    log_value = policy_params["params"]["std_logparam"]["log_value"]
    std_logparam = {"log_value": jnp.full_like(log_value, np.log(std))}
    return {**policy_params, "params": {**policy_params["params"], "std_logparam": std_logparam}}


def stored_template(learner: "Learner", ts: TrainingState, sde_noise: bool, obs_size: int,
                    privileged_size: int, action_size: int | None = None) -> TrainingState:
    """``ts`` reshaped as a checkpoint of the same networks with another noise (gSDE's or Brax's
    Gaussian), other input sizes or ``action_size`` actions stores it: the template that
    checkpoint is read into before ``gaussian_to_sde`` / ``widen_inputs`` / ``add_trigger`` bring
    it to ``learner``'s shapes."""
    cfg = dataclasses.replace(learner.cfg, exploration="sde" if sde_noise else "gaussian")
    net = make_networks(cfg, obs_size, privileged_size, action_size or learner.env.action_size)
    k_policy, k_value = jax.random.split(jax.random.PRNGKey(0))
    params = ppo_losses.PPONetworkParams(policy=net.policy_network.init(k_policy), value=net.value_network.init(k_value))
    norm = running_statistics.init_state(obs_spec(obs_size, privileged_size))
    return ts.replace(params=params, optimizer_state=make_optimizer(cfg).init(params), normalizer_params=norm)


def _fresh_optimizer(learner: "Learner", ts: TrainingState, params) -> TrainingState:
    """``ts`` with ``params`` and a fresh optimiser state for them (Adam's moments at 0), its
    learning rate kept (the adaptive-KL schedule's)."""
    fresh = learner.optimizer.init(params)
    inject = fresh[-1]
    lr = ts.optimizer_state[-1].hyperparams["learning_rate"]
    fresh = (*fresh[:-1], inject._replace(hyperparams={**inject.hyperparams, "learning_rate": lr}))
    return ts.replace(params=params, optimizer_state=fresh)


def gaussian_to_sde(learner: "Learner", ts: TrainingState) -> TrainingState:
    """A Gaussian policy's state as a gSDE learner's start (``sde.from_gaussian``: the same mean,
    the same std per action); the optimiser's moments start afresh, its learning rate is kept."""
    return _fresh_optimizer(learner, ts, ts.params.replace(
        policy=sde.from_gaussian(ts.params.policy, learner.cfg.policy_hidden[-1])))


def widen_inputs(learner: "Learner", ts: TrainingState, policy_columns=(), critic_columns=()) -> TrainingState:
    """A state whose policy (critic) read an observation without the entries at ``policy_columns``
    (``critic_columns``; their indices in ``learner``'s inputs), brought to them: zero input weights
    for the new entries, so both act exactly as before, and normaliser entries of mean 0 and std 1
    with the old sample count (as ``forget_observations`` gives an entry it never saw vary). The
    optimiser's moments start afresh, its learning rate is kept."""
    sizes = {POLICY_KEY: learner.env.observation_size, CRITIC_KEY: learner.env.privileged_size}
    columns = {POLICY_KEY: policy_columns, CRITIC_KEY: critic_columns}
    layers = {POLICY_KEY: ("policy", "MLP_0"), CRITIC_KEY: ("value", None)}
    norm = ts.normalizer_params
    count = float(_sample_count(norm))
    params = ts.params
    for key, n_new in sizes.items():
        added = np.zeros(n_new, bool)
        added[np.asarray(columns[key], int)] = True
        keep = np.flatnonzero(~added)

        def grow(old, fill, keep=keep, n_new=n_new):
            return jnp.full((n_new,) + old.shape[1:], fill, old.dtype).at[keep].set(old)

        net, mlp = layers[key]
        tree = getattr(params, net)
        inner = tree["params"][mlp] if mlp else tree["params"]
        kernel = inner["hidden_0"]["kernel"]
        if kernel.shape[0] == n_new:
            continue
        if kernel.shape[0] != len(keep):
            raise UserError(f"the checkpoint's {net} reads {kernel.shape[0]} input entries; this environment gives it "
                            f"{n_new}, of which {int(added.sum())} are new: not the same inputs with entries added. "
                            "Warm-start from a run with these inputs, or start afresh.")
        inner = {**inner, "hidden_0": {**inner["hidden_0"], "kernel": grow(kernel, 0.0)}}
        tree = {**tree, "params": {**tree["params"], mlp: inner} if mlp else inner}
        params = params.replace(**{net: tree})
        norm = norm.replace(mean={**norm.mean, key: grow(norm.mean[key], 0.0)},
                            std={**norm.std, key: grow(norm.std[key], 1.0)},
                            summed_variance={**norm.summed_variance, key: grow(norm.summed_variance[key], count)})
    return _fresh_optimizer(learner, ts.replace(normalizer_params=norm), params)


def with_trigger(policy_params: dict, mean: float, std: float) -> dict:
    """A Gaussian policy's parameters with its last action, the gait trigger
    (``env.gait.trigger_hold_s``), at ``mean`` whatever the observation (zero weights) and ``std``."""
    p = policy_params["params"]
    if sde.PARAM in p:
        raise UserError("the gait trigger (env.gait.trigger_hold_s > 0) has no gSDE form: set ppo.exploration=gaussian")
    dense = {"kernel": p["Dense_0"]["kernel"].at[:, -1].set(0.0), "bias": p["Dense_0"]["bias"].at[-1].set(mean)}
    return _with_trigger_log_std({**policy_params, "params": {**p, "Dense_0": dense}}, np.log(std))


def _with_trigger_log_std(policy_tree: dict, value) -> dict:
    """A Gaussian policy's parameter tree (or its gradients) with the last action's (the gait
    trigger's) ``std_logparam`` entry set to ``value``."""
    p = policy_tree["params"]
    log_value = jnp.asarray(p["std_logparam"]["log_value"]).at[-1].set(value)
    return {**policy_tree, "params": {**p, "std_logparam": {"log_value": log_value}}}


def add_trigger(learner: "Learner", ts: TrainingState) -> TrainingState:
    """A state whose policy has one action fewer than ``learner``'s (a policy trained without the
    gait trigger) with the trigger added after its actions (``with_trigger``: the learner's initial
    mean and std): the motors' actions as before. The optimiser's moments start afresh, its
    learning rate is kept."""
    p = ts.params.policy["params"]
    dense = {"kernel": jnp.pad(p["Dense_0"]["kernel"], ((0, 0), (0, 1))), "bias": jnp.pad(p["Dense_0"]["bias"], (0, 1))}
    log_value = jnp.pad(p["std_logparam"]["log_value"], (0, 1))
    policy = {**ts.params.policy, "params": {**p, "Dense_0": dense, "std_logparam": {"log_value": log_value}}}
    policy = with_trigger(policy, learner.cfg.trigger_init_mean, learner.cfg.trigger_init_std)
    return _fresh_optimizer(learner, ts, ts.params.replace(policy=policy))


def make_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    # inject_hyperparams keeps the learning rate in the optimiser state, where Brax's adaptive-KL
    # schedule changes it (and a checkpoint keeps it)
    adam = optax.inject_hyperparams(optax.adam)(learning_rate=cfg.learning_rate)
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), adam)


class Learner:
    """``devices``: the local devices to train over (default: all of them; each takes an equal
    share of ``ppo.num_envs``). Over several hosts (``jax.distributed.initialize()`` first),
    ``ppo.num_envs`` is each host's share and the collectives span every host's devices."""

    def __init__(self, env: LocomotionEnv, cfg: PPOConfig, devices=None):
        self.cfg, self.env = cfg, env
        self.benv = BraxEnv(env, with_step=cfg.noise_hold_steps > 1 or cfg.exploration == "sde")
        self.devices = list(devices) if devices is not None else jax.local_devices()
        n = len(self.devices)
        if cfg.num_envs % n:
            raise UserError(f"ppo.num_envs ({cfg.num_envs}) must be a multiple of the {n} local devices: "
                            f"set ppo.num_envs to a multiple of {n}")
        self.network = make_networks(cfg, env.observation_size, env.privileged_size, env.action_size)
        self.make_policy = ppo_networks.make_inference_fn(self.network)
        self.optimizer = make_optimizer(cfg)
        # ppo.trigger_std: the trigger's std set at every start (held_trigger_std) and never updated
        self.holds_trigger_std = cfg.trigger_std > 0 and getattr(env, "gait_trigger", False)
        loss_fn = functools.partial(
            ppo_losses.compute_ppo_loss, ppo_network=self.network, entropy_cost=cfg.entropy_cost,
            discounting=cfg.discounting, reward_scaling=cfg.reward_scaling, gae_lambda=cfg.gae_lambda,
            clipping_epsilon=cfg.clipping_epsilon, normalize_advantage=cfg.normalize_advantage)
        if cfg.symmetry_weight > 0:
            mirror = mirror_of(env)
            loss_fn = _with_extra_loss(loss_fn, "symmetry_loss", cfg.symmetry_weight, lambda p, norm, obs: symmetry_loss(
                self.network, p, norm, obs[POLICY_KEY], mirror))
        if cfg.trigger_supervision > 0:
            if not getattr(env, "gait_trigger", False) or not env.cfg.gait.push_hold_s > 0:
                raise UserError("ppo.trigger_supervision > 0 trains the gait trigger to detect pushes: it needs "
                                "env.gait.trigger_hold_s > 0 (the trigger) and env.gait.push_hold_s > 0 (the push "
                                "allowance it learns to detect); set them, or ppo.trigger_supervision=0")
            loss_fn = _with_extra_loss(loss_fn, "trigger_loss", cfg.trigger_supervision,
                                       functools.partial(trigger_loss, self.network))
        if cfg.teacher_weight > 0:
            loss_fn = _with_extra_loss(loss_fn, "teacher_loss", cfg.teacher_weight,
                                       functools.partial(teacher_loss, self.network, Teacher.load(cfg.teacher_policy, env)))
        self._loss_and_grad = gradients.loss_and_pgrad(loss_fn, pmap_axis_name=AXIS, has_aux=True)
        # devices=None: JAX's own placement, whose axis spans every host's devices
        pmap = functools.partial(jax.pmap, axis_name=AXIS, devices=None if devices is None else self.devices)
        # Two programs per iteration: the rollout (policy and physics) and the update (GAE, SGD,
        # normaliser). The update does not depend on the robot, so JAX's disk cache (tests/conftest.py's,
        # a user's JAX_COMPILATION_CACHE_DIR) keeps one for every model variant that trains the same
        # networks and batch (the ablation's).
        self._pmapped_rollout = pmap(self._rollout, donate_argnums=(1,))
        self._pmapped_update = pmap(self._update, donate_argnums=(0,))
        self._reset = pmap(self.benv.reset)
        self._place = pmap(lambda tree: tree)

    # ------------------------------------------------------------------ state
    def init(self, seed: int) -> TrainingState:
        key = jax.random.PRNGKey(seed)
        k_policy, k_value, k_run = jax.random.split(key, 3)
        policy = self.network.policy_network.init(k_policy)
        if getattr(self.env, "gait_trigger", False):    # an environment without gaits has none
            policy = with_trigger(policy, self.cfg.trigger_init_mean, self.cfg.trigger_init_std)
        params = ppo_losses.PPONetworkParams(policy=policy, value=self.network.value_network.init(k_value))
        spec = obs_spec(self.env.observation_size, self.env.privileged_size)
        return TrainingState(params, self.optimizer.init(params), running_statistics.init_state(spec), k_run,
                             jnp.zeros((), jnp.int32))

    def held_trigger_std(self, ts: TrainingState) -> TrainingState:
        """``ts`` with the trigger's std at ``ppo.trigger_std`` where the learner holds it (else as is)."""
        if not self.holds_trigger_std:
            return ts
        policy = _with_trigger_log_std(ts.params.policy, np.log(self.cfg.trigger_std))
        return ts.replace(params=ts.params.replace(policy=policy))

    def replicate(self, ts: TrainingState):
        """One copy per device, placed as the iteration's own outputs are (through a pmap of the same
        axis name): arrays of ``jax.device_put_replicated`` carry another mesh and would make the
        second iteration compile again."""
        n = len(self.devices)
        stacked = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), ts)
        return self._place(_strip_weak_type(stacked))

    def unreplicate(self, ts):
        return jax.tree_util.tree_map(lambda x: x.addressable_shards[0].data.squeeze(0), ts)

    def iteration(self, ts: TrainingState, env_state: BraxState):
        """One training step on every device: ``(state, env_state) -> (state, env_state, stats)``."""
        # as Brax does around each call: weak types in or out would make the next call recompile
        ts, env_state = _strip_weak_type((ts, env_state))
        env_state, data, stats = self._pmapped_rollout(ts, env_state)
        ts, loss = self._pmapped_update(ts, data)
        return _strip_weak_type((ts, env_state, {**stats, **loss}))

    def iteration_programs(self) -> dict:
        """``name -> (pmapped function, abstract arguments)`` of the two programs ``iteration`` runs
        (``rollout``: ``(state, env_state)``; ``update``: ``(state, data)``), as
        ``jax.ShapeDtypeStruct`` trees with the device axis, for staging them (``jax.stages``)
        without running or compiling anything."""
        n = len(self.devices)
        ts = jax.eval_shape(lambda: _strip_weak_type(self.init(0)))
        ts = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((n, *x.shape), x.dtype), ts)
        env_state = jax.eval_shape(self.reset_envs, jax.random.PRNGKey(0))
        _, data, _ = jax.eval_shape(self._pmapped_rollout, ts, env_state)
        return {"rollout": (self._pmapped_rollout, (ts, env_state)), "update": (self._pmapped_update, (ts, data))}

    def reset_envs(self, key):
        # each host its own environments (one host: the key itself)
        key = jax.random.fold_in(key, jax.process_index()) if jax.process_count() > 1 else key
        keys = jax.random.split(key, self.cfg.num_envs).reshape(len(self.devices), -1, 2)
        return _strip_weak_type(self._reset(keys))

    # ------------------------------------------------------------------ one Brax training step
    def _sgd_epoch(self, carry, _, data, normalizer_params):
        optimizer_state, params, key = carry
        key, key_perm, key_grad = jax.random.split(key, 3)
        mb = self.cfg.num_minibatches

        def shuffle(x):
            return jax.random.permutation(key_perm, x).reshape((mb, -1) + x.shape[1:])

        def minibatch(carry, batch):
            optimizer_state, params, key = carry
            key, key_loss = jax.random.split(key)
            (_, metrics), grads = self._loss_and_grad(params, normalizer_params, batch, key_loss)
            if not self.cfg.learn_noise_std:
                grads = _frozen_std(grads)
            elif self.holds_trigger_std:
                grads = grads.replace(policy=_with_trigger_log_std(grads.policy, 0.0))
            if self.cfg.learning_rate_schedule == "ADAPTIVE_KL":
                # Brax's schedule (as rsl_rl's): divide the rate by 1.5 when the update moved the
                # policy by more than twice the desired KL, multiply when by less than half
                optimizer_state, lr = ppo_optimizer.adaptive_kl_learning_rate(
                    optimizer_state, jax.lax.pmean(metrics["kl_mean"], AXIS), self.cfg.desired_kl,
                    min_learning_rate=self.cfg.min_learning_rate, max_learning_rate=self.cfg.max_learning_rate)
            else:
                lr = optimizer_state[-1].hyperparams["learning_rate"]
            metrics["learning_rate"] = lr
            updates, optimizer_state = self.optimizer.update(grads, optimizer_state)
            return (optimizer_state, optax.apply_updates(params, updates), key), metrics

        (optimizer_state, params, _), metrics = jax.lax.scan(
            minibatch, (optimizer_state, params, key_grad), jax.tree_util.tree_map(shuffle, data), length=mb)
        return (optimizer_state, params, key), metrics

    def _rollout(self, ts: TrainingState, env_state: BraxState):
        """The iteration's data (``[rollouts * envs, T, ...]``) and the environment's statistics."""
        cfg = self.cfg
        _, key_unroll, _ = jax.random.split(ts.key, 3)
        params = (ts.normalizer_params, ts.params.policy)
        envs = cfg.num_envs // len(self.devices)
        if cfg.exploration == "sde":
            policy = _sde_sampling(self.network, params, envs, cfg.noise_hold_steps, key_unroll)
        else:
            policy = _per_env_sampling(self.make_policy(params), envs, cfg.noise_hold_steps, key_unroll)
        rollouts = cfg.batch_size * cfg.num_minibatches // cfg.num_envs

        def unroll(carry, _):
            state, key = carry
            key, key_next = jax.random.split(key)
            state, data = acting.generate_unroll(self.benv, state, policy, key, cfg.unroll_length,
                                                 extra_fields=("truncation", "metrics"))
            return (state, key_next), data

        (env_state, _), data = jax.lax.scan(unroll, (env_state, key_unroll), (), length=rollouts)
        # [rollouts, T, envs, ...] -> [rollouts * envs, T, ...]
        data = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 1, 2).reshape((-1, cfg.unroll_length) + x.shape[3:]),
                                      data)
        if self.benv.with_step:   # the networks' observations only (the normaliser's tree)
            data = data._replace(observation={k: data.observation[k] for k in (POLICY_KEY, CRITIC_KEY)},
                                 next_observation={k: data.next_observation[k] for k in (POLICY_KEY, CRITIC_KEY)})
        m = data.extras["state_extras"]["metrics"]
        stats = {
            "episodes": jax.lax.psum(jnp.sum(data.discount == 0.0), AXIS),
            "falls": jax.lax.psum(jnp.sum(m["fell"]), AXIS),
            "episode_length_sum": jax.lax.psum(jnp.sum(m["episode_length"]), AXIS),
            "diverged_total": jax.lax.psum(jnp.sum(env_state.pipeline_state.metrics["diverged"]), AXIS),
            "reward_per_step": jax.lax.pmean(jnp.mean(data.reward), AXIS),
            **{k: jax.lax.pmean(jnp.mean(v), AXIS) for k, v in m.items() if k.startswith(("reward/", "gait/", "command/"))},
        }
        if "gait/ordered" in m:   # falls with a gait ordered (a command, or stepping in place): survival per order
            stats["falls_gait"] = jax.lax.psum(jnp.sum(m["fell"] * m["gait/ordered"]), AXIS)
        # the update reads the loss's fields only
        extras = {**data.extras, "state_extras": {"truncation": data.extras["state_extras"]["truncation"]}}
        return env_state, data._replace(extras=extras), stats

    def _update(self, ts: TrainingState, data):
        """``num_updates_per_batch`` epochs of minibatch SGD on ``data`` and the normaliser's update."""
        cfg = self.cfg
        key_sgd, _, key_next = jax.random.split(ts.key, 3)
        # With the adaptive-KL schedule the normaliser is updated after SGD (as in Brax), so the KL
        # compares the policy before and after the update on the same normalised inputs.
        adaptive = cfg.learning_rate_schedule == "ADAPTIVE_KL"
        normalizer = ts.normalizer_params
        if cfg.normalize_observations and not adaptive:
            normalizer = running_statistics.update(normalizer, data.observation, pmap_axis_name=AXIS)
        (optimizer_state, params, _), loss = jax.lax.scan(
            functools.partial(self._sgd_epoch, data=data, normalizer_params=normalizer),
            (ts.optimizer_state, ts.params, key_sgd), (), length=cfg.num_updates_per_batch)
        if cfg.normalize_observations and adaptive:
            normalizer = running_statistics.update(normalizer, data.observation, pmap_axis_name=AXIS)
        new = TrainingState(params, optimizer_state, normalizer, key_next, ts.env_steps + cfg.steps_per_iteration)
        return new, {f"loss/{k}": jax.lax.pmean(jnp.mean(v), AXIS) for k, v in loss.items()}


def mirror_of(env: LocomotionEnv) -> symmetry.Mirror:
    """The left-right mirror of ``env``'s observation and actions; refuses a robot whose nominal
    pose is not symmetric (the mirror of ``q - q_nom`` would then not be ``q' - q_nom``)."""
    mirror = symmetry.Mirror(env.layout, env.cfg.history, ACTUATORS)
    q_nom = np.asarray(env.q_nom)
    if not np.allclose(q_nom[mirror.perm], q_nom, atol=1e-6):
        raise UserError("ppo.symmetry_weight > 0 needs a left-right symmetric nominal pose; this model's q_nom "
                        f"differs between sides by up to {np.max(np.abs(q_nom[mirror.perm] - q_nom)):.3g} rad: "
                        "set ppo.symmetry_weight=0")
    return mirror


def symmetry_loss(network, policy_params, normalizer_params, obs, mirror: symmetry.Mirror):
    """Yu, Turk & Liu's mirror loss, ``mean |mu(o) - M_a mu(M_o o)|^2`` over the batch and the
    actions, ``mu`` the policy's mean (the Gaussian's loc; tanh of it is the mode of tanh_normal,
    and a signed permutation commutes with tanh)."""
    def mean(o):   # make_networks' policy (a learned std) returns (loc, std)
        return network.policy_network.apply(normalizer_params, policy_params, {POLICY_KEY: o})[0]
    return jnp.mean((mean(obs) - mirror.action(mean(mirror.observation(obs, jnp)))) ** 2)


def _with_extra_loss(loss_fn, name: str, weight: float, term):
    """``loss_fn`` (Brax's PPO loss) plus ``weight`` x ``term(policy_params, normalizer_params,
    observation)``, reported as ``name``."""
    def loss(params, normalizer_params, data, rng):
        total, metrics = loss_fn(params, normalizer_params, data, rng)
        extra = term(params.policy, normalizer_params, data.observation)
        return total + weight * extra, {**metrics, name: extra}
    return loss


def trigger_loss(network, policy_params, normalizer_params, observation: dict):
    """``mean (mu_trigger(o) - y)^2`` over the batch, ``mu_trigger`` the gait trigger's mean (the
    Gaussian's loc; the trigger fires where the sampled action is > 0, the mode where ``mu`` is) and
    ``y`` +1 where the critic's observation of the same step shows the push allowance running (a
    large kick within ``env.gait.push_hold_s``), -1 elsewhere: a push detector on the policy's own
    observation, supervised by what only the simulation knows."""
    mu = network.policy_network.apply(normalizer_params, policy_params, {POLICY_KEY: observation[POLICY_KEY]})[0]
    pushed = observation[CRITIC_KEY][..., privileged_columns("gait")[0]] > 0
    return jnp.mean((mu[..., -1] - jnp.where(pushed, 1.0, -1.0)) ** 2)


@dataclasses.dataclass(frozen=True)
class Teacher:
    """A trained policy's mean on this environment's observations (``ppo.teacher_policy``): its
    network and parameters, the observation columns it reads (a policy trained without the walk
    stage's command x clock products reads all but those, which are 0 at zero command) and the
    command's columns, which pick the zero-command steps."""

    network: object
    params: tuple
    columns: np.ndarray
    command: np.ndarray

    @classmethod
    def load(cls, path: str, env) -> "Teacher":
        from bruce_rl.training.checkpoint import load_policy   # checkpoint imports this module

        where = Path(path)
        if not ((where / "policy.msgpack").is_file() or (where.suffix == ".msgpack" and where.is_file())):
            raise UserError(f"ppo.teacher_policy {path}: no policy folder there (policy.json + policy.msgpack); "
                            "export one with bruce-rl train --export, or name another")
        network, params, meta = load_policy(path)
        n, layout, history = env.observation_size, env.layout, env.cfg.history
        columns = np.arange(n)
        if meta["observation_size"] != n:
            products = layout.columns("clock_command", history) if layout.clock_command else np.zeros(0, int)
            columns = np.setdiff1d(columns, products)
            if meta["observation_size"] != len(columns):
                raise UserError(f"ppo.teacher_policy {path} reads {meta['observation_size']} observation entries, "
                                f"this environment {n} ({len(columns)} without its command x clock products): "
                                "use a teacher trained with this environment's observation settings")
        if meta["action_size"] != env.action_size:
            raise UserError(f"ppo.teacher_policy {path} has {meta['action_size']} actions, this environment "
                            f"{env.action_size}: use a teacher with the same gait trigger setting "
                            "(env.gait.trigger_hold_s)")
        return cls(network, params, columns, layout.columns("command", history))


def teacher_loss(network, teacher: Teacher, policy_params, normalizer_params, observation: dict):
    """``mean |mu(o) - mu_teacher(o)|^2`` over the batch's zero-command steps and the actions (0
    where the batch has none), both means the Gaussians' locs: the student's on its observation
    and normaliser, the teacher's on the columns it reads and its own normaliser. The states are the
    student's own (PPO's rollout), so the teacher answers where the student goes (DAgger's data)."""
    obs = observation[POLICY_KEY]
    mu = network.policy_network.apply(normalizer_params, policy_params, {POLICY_KEY: obs})[0]
    t_norm, t_params = teacher.params
    target = teacher.network.policy_network.apply(t_norm, t_params, {POLICY_KEY: obs[..., teacher.columns]})[0]
    zero = jnp.all(obs[..., teacher.command] == 0.0, axis=-1)
    per_step = jnp.mean((mu - jax.lax.stop_gradient(target)) ** 2, axis=-1)
    return jnp.sum(jnp.where(zero, per_step, 0.0)) / jnp.maximum(jnp.sum(zero), 1)


def _per_env_sampling(policy, envs_per_device: int, hold: int = 1, rollout_key=None):
    """``policy`` with each environment's action noise drawn from the step's key folded with the
    environment's global index (device index x its share + local index). The devices share one
    training key, so a policy sampling from it directly would give every device the same noise
    (environment i of each device the same exploration); and the data of an iteration is then the
    same however the environments are spread over devices.

    ``hold`` > 1 (``ppo.noise_hold_steps``; not Brax's): the noise is drawn once per ``hold``
    episode steps from ``rollout_key`` (the iteration's) folded with the environment's index and
    ``step // hold``, so each action is still the Gaussian ``mu + std * n`` PPO's ratio assumes, but
    consecutive actions share ``n``: a perturbation that lasts long enough to move a foot."""
    def sample(obs, key):
        if hold > 1:
            keys = _env_keys(rollout_key, envs_per_device, obs[STEP_KEY], hold)
        else:
            envs = jax.lax.axis_index(AXIS) * envs_per_device + jnp.arange(envs_per_device)
            keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(envs)
        return jax.vmap(policy)(obs, keys)
    return sample


def _frozen_std(grads: ppo_losses.PPONetworkParams) -> ppo_losses.PPONetworkParams:
    """The gradients with the policy's noise scale (Brax's ``std_logparam``, gSDE's matrix) zeroed:
    Adam then never moves it (its moments stay 0)."""
    noise = ("std_logparam", sde.PARAM)
    policy = jax.tree_util.tree_map_with_path(
        lambda path, g: jnp.zeros_like(g) if any(getattr(k, "key", None) in noise for k in path) else g, grads.policy)
    return grads.replace(policy=policy)


def _env_keys(rollout_key, envs_per_device: int, step, hold: int):
    """One key per environment and hold: the rollout's key folded with the environment's global
    index and ``step // hold``."""
    envs = jax.lax.axis_index(AXIS) * envs_per_device + jnp.arange(envs_per_device)
    return jax.vmap(lambda i, b: jax.random.fold_in(jax.random.fold_in(rollout_key, i), b))(envs, step // hold)


def _sde_sampling(network, params, envs_per_device: int, hold: int, rollout_key):
    """gSDE's rollout policy (``training/sde.py``): each environment's noise matrix drawn from
    its key for the current hold of ``hold`` episode steps."""
    def sample(obs, _):
        keys = _env_keys(rollout_key, envs_per_device, obs[STEP_KEY], hold)
        return sde.sample(network.policy_network, network.parametric_action_distribution, params,
                          {POLICY_KEY: obs[POLICY_KEY]}, keys)
    return sample


def _strip_weak_type(tree):
    """Weakly-typed leaves (Python scalars) of a first state would make the second call recompile."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def deterministic_policy(network, params):
    """``obs [..., obs_size] -> action`` of the policy's mode (tanh of the mean): evaluation, export."""
    policy = ppo_networks.make_inference_fn(network)(params, deterministic=True)
    return lambda obs: policy({POLICY_KEY: obs}, jax.random.PRNGKey(0))[0]
