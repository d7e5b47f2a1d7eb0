"""Evaluation suite: metrics on hand-made trajectories, the push in MuJoCo, the report in Chromium.

The expectations are computed here from the trajectories' construction (known frequency, known
decay, known air time), never from the suite's own output.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess

import jax
import numpy as np
import pytest

from bruce_rl.evaluation import metrics

# the module's fixtures (a trained policy's evaluation) are built once: one xdist worker
pytestmark = pytest.mark.xdist_group("evaluation")

DT = 0.02


# ---------------------------------------------------------------------- hand-made trajectories
def _push_velocity(decay_s: float, t_push: float = 0.66, v0: float = 0.38, seconds: float = 8.0):
    """Standstill, then a push of v0 at t_push decaying exponentially: |v| < 0.05 from
    t_push + decay_s * ln(v0 / 0.05) on."""
    t = np.arange(int(round(seconds / DT)) + 1) * DT
    v = np.zeros((len(t), 2))
    after = t >= t_push
    v[after, 0] = v0 * np.exp(-(t[after] - t_push) / decay_s)
    return t, v


def test_recovery_time_of_a_decaying_push_matches_its_time_constant():
    tau = 0.8
    t, v = _push_velocity(tau)
    expected = tau * np.log(0.38 / 0.05)          # 1.62 s
    got = metrics.recovery_time(t, v, 0.66, threshold=0.05, window_s=DT)   # no smoothing: exact crossing
    assert abs(got - expected) <= DT + 1e-9
    # with the default 0.2-s mean the crossing comes later, never earlier
    smooth = metrics.recovery_time(t, v, 0.66, threshold=0.05)
    assert expected - 1e-9 <= smooth <= expected + 0.2


def test_a_fall_is_a_failure_and_never_recovers():
    t = np.arange(0, 3.0 + DT / 2, DT)
    v = np.zeros((len(t), 2))
    v[t >= 0.66, 0] = 0.38 + 2.0 * (t[t >= 0.66] - 0.66)      # accelerating away: falling
    assert metrics.recovery_time(t, v, 0.66) is None
    assert not metrics.survived(1.4)
    assert metrics.survived(None)


def test_a_recovery_that_is_still_moving_at_the_end_is_not_settled():
    t, v = _push_velocity(0.8, seconds=1.8)        # ends before |v| < 0.05 (at 2.28 s)
    assert metrics.recovery_time(t, v, 0.66, window_s=DT) is None


def _gait(freq_hz: float, seconds: float, duty: float = 0.6, phase: float = 0.0, chatter: bool = True):
    """Contact of one foot stepping at freq_hz: in contact for ``duty`` of each cycle, with
    one-sample chatter right after each touchdown."""
    t = np.arange(int(round(seconds / DT))) * DT
    c = np.mod(t * freq_hz + phase, 1.0) < duty
    if chatter:
        td = np.flatnonzero(c[1:] & ~c[:-1]) + 1
        c[td[td + 1 < len(c)] + 1] = False
    return c


@pytest.mark.parametrize("freq", [1.9, 1.5, 2.4])
def test_gait_frequency_of_a_synthetic_contact_signal(freq):
    c = _gait(freq, 10.0, phase=0.37)
    got = metrics.gait_frequency(c, DT)
    assert got == pytest.approx(freq, abs=0.03)
    # both feet in antiphase give the same stepping frequency
    both = np.stack([c, _gait(freq, 10.0, phase=0.87)], axis=1)
    assert metrics.gait_frequency_both(both, DT) == pytest.approx(freq, abs=0.03)


def test_no_gait_frequency_and_no_steps_when_standing():
    standing = np.ones((500, 2), bool)
    assert metrics.gait_frequency(standing[:, 0], DT) is None
    assert metrics.steps_taken(standing, DT) == 0


def test_steps_are_touchdowns_after_the_given_time_chatter_ignored():
    c = np.ones((300, 2), bool)
    c[40:55, 0] = False          # right foot step at 0.8-1.1 s (before t_from)
    c[100:120, 1] = False        # left step, lands at 2.4 s
    c[121, 1] = False            # one-sample chatter after the landing: not a second step
    c[200:230, 0] = False        # right step, lands at 4.6 s
    c[260, 0] = False            # a one-sample flicker in stance: not a step
    assert metrics.steps_taken(c, DT) == 3
    assert metrics.steps_taken(c, DT, t_from=1.5) == 2


def test_one_leg_air_time_after_the_push():
    c = np.ones((250, 2), bool)
    c[10:30, 1] = False           # before the push (t < 0.66 s): not counted
    c[40:93, 1] = False           # left foot off 0.80 s .. 1.86 s: 53 samples = 1.06 s
    c[150:160, :] = False         # both feet off (a hop): not single support
    assert metrics.longest_air_time(c, DT, t_from=0.66) == pytest.approx(1.06)
    assert metrics.longest_air_time(np.ones((100, 2), bool), DT) == 0.0


def test_peak_speed_and_tracking_in_the_heading_frame():
    t = np.arange(0, 10.0, DT)
    # accelerating to 0.18 m/s along +y while facing +y (yaw 90 deg): forward speed 0.18
    v = np.minimum(t / 2.0, 1.0) * 0.18
    vel = np.stack([np.zeros_like(t), v], axis=1)
    yaw = np.full_like(t, np.pi / 2)
    quat = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], axis=1)
    fwd = np.cumsum(metrics.heading_velocity(vel, metrics.yaw_of(quat))[:, 0]) * DT
    assert metrics.peak_speed(fwd, DT) == pytest.approx(0.18, abs=2e-3)
    tr = metrics.tracking(t, vel, quat, (0.18, 0.0, 0.0), t_from=2.0)
    assert tr["measured"][0] == pytest.approx(0.18, abs=1e-3)
    assert abs(tr["measured"][1]) < 1e-6 and abs(tr["measured"][2]) < 1e-6
    assert tr["error_lin"] < 1e-3
    tr = metrics.tracking(t, vel, quat, (0.0, 0.1, 0.0), t_from=2.0)
    assert tr["error_lin"] == pytest.approx(np.hypot(0.18, 0.1), abs=1e-3)


def _traj(job, vel_xy, contact=None, fell_at=None):
    from bruce_rl.evaluation.rollout import Trajectory

    T = len(vel_xy)
    qpos = np.zeros((T, 7))
    qpos[:, 3] = 1.0                                   # upright, facing +x
    qpos[:, 0] = np.cumsum(vel_xy[:, 0]) * DT
    qpos[:, 2] = 0.37
    vel = np.zeros((T, 6))
    vel[:, :2] = vel_xy
    contact = np.ones((T, 2), bool) if contact is None else contact
    return Trajectory(job, DT, qpos, vel, contact, vel[:, :3].copy(), fell_at, base_qadr=0)  # a bare free joint


def test_scenario_summaries_of_hand_made_runs():
    """The suite's per-scenario criteria on a recovery, a fall, a surface fall and a walk."""
    from bruce_rl.evaluation import scenarios, surfaces
    from bruce_rl.evaluation.suite import summarize

    s = scenarios.suite("quick")
    push = scenarios.Job("push", "push/forward", 0, 8.0, pushes=((0.66, 0.38, 0.0),))
    _, v = _push_velocity(0.8)
    recovered = _traj(push, v)
    _, v_fall = _push_velocity(0.8, seconds=1.3)
    fallen = _traj(dataclasses.replace(push, episode=1), v_fall * 0 + 0.5, fell_at=1.3)
    grass = scenarios.Job("surfaces", "surfaces/synthetic_grass", 0, 10.0, surface=surfaces.GRASS, step_in_place=True)
    t = np.arange(501) * DT
    stepping = np.stack([_gait(1.9, 10.02), _gait(1.9, 10.02, phase=0.5)], axis=1)
    stand = scenarios.Job("surfaces", "standing/training", 0, 10.0)
    walk = scenarios.Job("walking", "walking", 0, 10.0, command=(0.15, 0.0, 0.0))
    v_walk = np.stack([np.full_like(t, 0.15), np.zeros_like(t)], axis=1)
    res = summarize([recovered, fallen, _traj(grass, np.zeros((501, 2)), stepping[:501]),
                     _traj(dataclasses.replace(grass, episode=1), np.zeros((90, 2)), fell_at=1.8),
                     _traj(dataclasses.replace(grass, episode=2), np.zeros((501, 2))),      # stood: no stepping
                     _traj(walk, v_walk, stepping[:501]), _traj(stand, np.zeros((501, 2))),
                     _traj(dataclasses.replace(stand, episode=1), np.zeros((501, 2)), stepping[:501])], s, 1.9)
    fwd = res["push"]["forward"]
    assert fwd["success_rate"] == 0.5
    assert fwd["recovery_time_s"][1] is None
    # 0.2-s mean of a decay of 0.8 s from 0.38 m/s: below 0.05 m/s between 1.62 s and 1.82 s after the push
    assert 0.8 * np.log(0.38 / 0.05) - 1e-9 <= fwd["recovery_time_s"][0] <= 0.8 * np.log(0.38 / 0.05) + 0.2
    # in-place stepping: a success needs the steps (half of 2 x 1.9 Hz x 10 s = 19 touchdowns) and no fall
    grass_res = res["surfaces"]["synthetic_grass"]
    assert grass_res["success_rate"] == pytest.approx(1 / 3) and grass_res["survival"] == pytest.approx(2 / 3)
    assert grass_res["steps_needed"] == pytest.approx(19.0) and grass_res["steps_taken"][0] >= 36
    # standing: touchdowns per 10 s (none when standing still; ~38 for the 1.9 Hz gait)
    st = res["standing"]["training"]
    assert st["success_rate"] == 1.0 and st["touchdowns_per_10s_max"] == pytest.approx(38, abs=2)
    assert st["touchdowns_per_10s_mean"] == pytest.approx(19, abs=1)
    w = res["walking"]
    assert w["success_rate"] == 1.0 and w["gait_frequency_hz_mean"] == pytest.approx(1.9, abs=0.03)
    assert w["peak_forward_speed_mps"] == pytest.approx(0.15, abs=1e-3)
    assert w["mean_forward_speed_mps"] == pytest.approx(0.15, abs=1e-3)


def test_push_stepping_orders_only_the_push_and_one_leg_runs_to_step():
    """``--push-stepping``: the same pushes (times, speeds, seeds) with the order to step in place;
    the other scenarios as without it."""
    from bruce_rl.env.config import stage
    from bruce_rl.evaluation import scenarios

    s, cfg = scenarios.suite("paper"), stage("kicks")
    args = (s, 0.2, cfg.disturbances, cfg.control_dt_s, ("push", "one_leg", "walking", "surfaces"))
    plain, ordered = scenarios.jobs(*args), scenarios.jobs(*args, push_stepping=True)
    assert len(plain) == len(ordered)
    for a, b in zip(plain, ordered):
        assert (a.label, a.pushes, a.seed) == (b.label, b.pushes, b.seed)
        pushed = a.scenario in ("push", "one_leg")
        assert not a.step_in_place or a.scenario == "surfaces"
        assert b.step_in_place == (pushed or a.step_in_place)
    assert sum(b.scenario == "push" and b.step_in_place for b in ordered) == 5 * s.episodes


def test_bad_policy_path_is_a_user_error(tmp_path):
    from bruce_rl.evaluation.suite import load
    from bruce_rl.files import UserError

    with pytest.raises(UserError, match="policy.json"):
        load(str(tmp_path / "nothing"))


def test_figures_and_videos_are_written_whole_or_not_at_all(tmp_path):
    """``files.atomic_path``, which the figures, videos and training curves write through: the
    writer gets a name with the file's suffix (its format), the file appears only when the block
    ends, and a failing writer leaves the old file and no temporary one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bruce_rl.files import UserError, atomic_path

    path = tmp_path / "plot.png"
    path.write_bytes(b"old")
    with atomic_path(path) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png" and path.read_bytes() == b"old"
        fig = plt.figure()
        fig.savefig(tmp)
        plt.close(fig)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    new = path.read_bytes()
    with pytest.raises(RuntimeError, match="writer failed"), atomic_path(path) as tmp:
        tmp.write_bytes(b"partial")
        raise RuntimeError("writer failed")
    assert path.read_bytes() == new and sorted(p.name for p in tmp_path.iterdir()) == ["plot.png"]
    with pytest.raises(UserError, match="does not exist"), atomic_path(tmp_path / "no" / "plot.png"):
        pass


# ---------------------------------------------------------------------- end to end (one compile)
def _make_policy(path):
    """A fresh stand policy folder as training writes it (near-zero actions)."""
    from bruce_rl.env import observation
    from bruce_rl.env.config import paper_stage
    from bruce_rl.env.locomotion import PRIVILEGED_SIZE
    from bruce_rl.model import ACTUATORS
    from bruce_rl.training.checkpoint import save_policy
    from bruce_rl.config_io import to_dict
    from bruce_rl.training.config import PPOConfig
    from bruce_rl.training.ppo import fresh_policy_tree, make_networks

    cfg = PPOConfig(num_envs=8, batch_size=8, num_minibatches=1, policy_hidden=(16, 16), value_hidden=(16, 16))
    env_cfg = paper_stage("stand")
    n = env_cfg.history * observation.Layout(env_cfg.gyro).size
    net = make_networks(cfg, n, PRIVILEGED_SIZE, len(ACTUATORS))
    tree = fresh_policy_tree(net, n, PRIVILEGED_SIZE)
    params = net.policy_network.init(jax.random.PRNGKey(0))
    meta = {"ppo": to_dict(cfg), "env": to_dict(env_cfg), "stage": "stand", "observation_size": n,
            "privileged_size": PRIVILEGED_SIZE, "action_size": len(ACTUATORS), "actuators": list(ACTUATORS),
            "provenance": {"command": "tests/test_evaluation.py"}}
    save_policy(path, tree["normalizer"], params, meta)
    return path


@pytest.fixture(scope="module")
def pushed(tmp_path_factory):
    """The quick suite's push scenarios and push envelope on a fresh policy, in MuJoCo C, with the
    forward push's video."""
    from bruce_rl.evaluation.suite import run_suite

    root = tmp_path_factory.mktemp("eval")
    policy = _make_policy(root / "policy")
    trajs: list = []
    results = run_suite(policy=str(policy), suite_name="quick", out=root / "out", only=("push", "envelope"),
                       progress=lambda _m: None, trajectories=trajs)
    return root / "out", results, {t.job.label: t for t in trajs}


def test_push_is_applied_at_the_requested_time_and_magnitude(pushed):
    """MuJoCo's base_linvel sensor (end of each control step) jumps by the push between the step
    ending at 0.66 s and the next, and nowhere before."""
    _, _, trajs = pushed
    for label, (vx, vy) in (("push/forward", (0.38, 0.0)), ("push/right", (0.0, -0.3))):
        tr = trajs[label]
        k = int(round(0.66 / DT))                          # the push follows control step 33
        dv = np.diff(tr.sensor_vel[:, :2], axis=0)         # dv[i]: sample i -> i+1
        assert np.all(np.linalg.norm(dv[:k], axis=1) < 0.05), "a jump before the push time"
        jump = dv[k]
        # 20 ms of contact forces after the push take a little of it back: within 0.06 m/s
        assert jump[0] == pytest.approx(vx, abs=0.06) and jump[1] == pytest.approx(vy, abs=0.06)
        assert float(np.dot(jump, (vx, vy))) > 0.85 * (vx * vx + vy * vy)
        assert tr.t[k] == pytest.approx(0.66)


def test_push_results_and_files(pushed):
    out, results, _ = pushed
    on_disk = json.loads((out / "results.json").read_text())
    assert set(on_disk["scenarios"]["push"]) == {"forward", "backward", "left", "right", "forward_0.5"}
    fwd = on_disk["scenarios"]["push"]["forward"]
    assert fwd["push_mps"] == [0.38, 0.0] and fwd["time_s"] == 0.66
    assert fwd["velocity_jump_mps"] == pytest.approx(0.38, abs=0.02)   # the state MuJoCo integrates from
    for name in ("results.md", "runs.csv", "push_forward.png", "push_forward.mp4"):
        assert (out / name).stat().st_size > 0, name
    assert "| forward |" in (out / "results.md").read_text()


def test_push_envelope_of_the_ankles_alone(pushed):
    """A fresh policy holds the standing pose (the ankle strategy only): by the capture point (CoM
    0.355 m high, toe 0.05 m and heel 0.035 m from the ankle) it absorbs about 0.26 m/s forward and
    0.18 m/s backward, so of the quick envelope's 0.1 and 0.3 m/s it recovers 0.1 only; sideways the
    outer sole's edge is 0.086 m from the midline (feet at +/-0.076 m, sole radius 0.01 m): about
    0.45 m/s, so it recovers both."""
    out, results, _ = pushed
    env = results["scenarios"]["envelope"]
    assert [r["speed_mps"] for r in env["forward"]["speeds"]] == [0.1, 0.3]
    assert env["forward"]["largest_recovered_mps"] == 0.1 and env["backward"]["largest_recovered_mps"] == 0.1
    assert env["left"]["largest_recovered_mps"] == 0.3 and env["right"]["largest_recovered_mps"] == 0.3
    assert "Push-recovery envelope" in (out / "results.md").read_text()


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome", "headless_shell"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def test_report_renders_in_headless_chromium(pushed, tmp_path):
    from bruce_rl.evaluation.report import write_report

    out, _, _ = pushed
    html = write_report(out, tmp_path / "report.html")
    text = html.read_text()
    assert "data:image/png;base64," in text and "data:video/mp4;base64," in text
    assert "src=\"http" not in text and "href=\"http" not in text      # self-contained
    exe = _chromium()
    if exe is None:
        pytest.skip("no chromium binary on PATH (Debian: apt-get install -y --no-install-recommends chromium)")
    dom = subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                          "--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=60).stdout
    n_img = text.count("<img ")
    assert n_img >= 3
    assert f'data-images-ok="{n_img}/{n_img}"' in dom, "Chromium did not decode every embedded image"
    assert "Standstill pushes" in dom
