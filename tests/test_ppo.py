"""Tests of ppo_stack.py: GAE, the stage curriculum, a tiny training run, resume, bad arguments, torchrun.

FakeStackEnv follows the StackEnv interface of docs/interface.md with a success rate per stage that the test
controls; it also has state_dict()/load_state_dict(), so resume can be checked bit for bit.
"""

from __future__ import annotations

import dataclasses
import glob
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import types
import unittest.mock
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tools")]  # here too: the torchrun test's script imports this file

import ppo_eval  # noqa: E402
import ppo_plot  # noqa: E402
import ppo_cli  # noqa: E402
import ppo_stack  # noqa: E402
import stack_env  # noqa: E402
from ppo_stack import Agent, Args, PPOConfig, StageCurriculum, compute_gae, ppo_update, train  # noqa: E402

torch.set_num_threads(1)


class FakeStackEnv:
    """StackEnv's interface (docs/interface.md) without physics. Each episode succeeds (terminated) after
    `success_length` steps with probability success_prob[stage], otherwise it is truncated at the episode
    length. Observations are a random walk pushed by the actions, so the policy matters for the reward."""

    def __init__(self, num_envs, num_objects=3, seed=0, *, episode_length=150, success_prob=None,
                 success_length=3, obs_dim=10, **unused):
        self.num_envs, self.num_objects, self.episode_length = num_envs, num_objects, episode_length
        self.device, self.obs_dim = torch.device("cpu"), obs_dim
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (9,), np.float32)
        self.reward_scales = {"dist": 5.0, "bonus": 150.0}
        self.success_prob = success_prob or {s: 0.5 for s in range(1, num_objects + 1)}
        self.success_length = success_length
        self.gen = torch.Generator().manual_seed(seed)
        self.active_objects = torch.ones(num_envs, dtype=torch.long)
        self._pending = self.active_objects.clone()
        self.state = torch.zeros(num_envs, obs_dim)
        self.t = torch.zeros(num_envs, dtype=torch.long)
        self.goal = torch.zeros(num_envs, 3)
        self.will_succeed = torch.zeros(num_envs, dtype=torch.bool)
        self.ep = {k: torch.zeros(num_envs) for k in ("r", "reward/dist", "reward/bonus")}
        self.steps, self.scale_changes = 0, []

    def set_active_objects(self, s):
        self._pending = torch.as_tensor(s).long().expand(self.num_envs).clone()

    def set_reward_scales(self, scales):  # recorded only: this env's reward has no lambdas to change
        self.scale_changes.append((int(self.steps), dict(scales)))

    def _reset(self, mask):
        n = int(mask.sum())
        self.active_objects[mask] = self._pending[mask]
        p = torch.tensor([self.success_prob[int(s)] for s in self.active_objects[mask]])
        self.will_succeed[mask] = torch.rand(n, generator=self.gen) < p
        self.state[mask] = torch.randn(n, self.obs_dim, generator=self.gen)
        self.t[mask] = 0
        self.goal[mask] = self.state[mask, :3]  # any values; no draw, so the episodes stay as they were
        for v in self.ep.values():
            v[mask] = 0

    def reset(self, seed=None):
        if seed is not None:
            self.gen.manual_seed(seed)
        self._reset(torch.ones(self.num_envs, dtype=torch.bool))
        return self.state.clone(), {}

    def step(self, actions):
        a = torch.as_tensor(actions, dtype=torch.float32).clamp(-1, 1)
        self.steps += 1
        self.state[:, :9] += 0.1 * a
        self.state += 0.05 * torch.randn(self.state.shape, generator=self.gen)
        self.t += 1
        terminated = self.will_succeed & (self.t >= self.success_length)
        truncated = ~terminated & (self.t >= self.episode_length)
        terms = {"dist": -5.0 * self.state.abs().mean(1), "bonus": 150.0 * terminated.float()}
        reward = terms["dist"] + terms["bonus"]
        self.ep["r"] += reward
        for k, v in terms.items():
            self.ep[f"reward/{k}"] += v
        done = terminated | truncated
        episode = {"l": self.t.float(), "success": terminated.float(), "stage": self.active_objects.float(),
                   "ee_to_object": self.state[:, 0].abs(), "object_lift": self.state[:, 1].abs(),
                   "top_speed": self.state[:, 2].abs(),
                   **{k: v.clone() for k, v in self.ep.items()}}
        infos = {"final_obs": self.state.clone(), "_final_obs": done, "episode": episode, "_episode": done,
                 "reward_terms": terms, "sim_resets": 0}
        self._reset(done)
        return self.state.clone(), reward, terminated, truncated, infos

    def state_dict(self):
        return {"gen": self.gen.get_state(), "active": self.active_objects.clone(), "pending": self._pending.clone(),
                "state": self.state.clone(), "t": self.t.clone(), "will": self.will_succeed.clone(),
                "ep": {k: v.clone() for k, v in self.ep.items()}, "episode_length": self.episode_length}

    def load_state_dict(self, s):
        self.gen.set_state(s["gen"])
        self.active_objects, self._pending = s["active"].clone(), s["pending"].clone()
        self.state, self.t, self.will_succeed = s["state"].clone(), s["t"].clone(), s["will"].clone()
        self.ep = {k: v.clone() for k, v in s["ep"].items()}
        self.episode_length = s["episode_length"]


def fake_env_fn(success_prob=None, success_length=3):
    def env_fn(args, num_envs, seed, device, nthread):
        return FakeStackEnv(num_envs, args.num_objects, seed, episode_length=ppo_stack.episode_length_for(args, 1),
                            success_prob=success_prob, success_length=success_length)
    return env_fn


def tiny_args(tmp_path, **kw) -> Args:
    base = dict(num_envs=4, horizon=8, episode_length=8, minibatch_size=16, update_epochs=2, hidden=(32, 32),
                total_timesteps=2 * 8 * 4, runs_dir=str(tmp_path / "runs"), run_name="tiny", torch_threads=1,
                env_threads=1, seed=3, stage_window=None)
    base.update(kw)
    return Args(**base)


# ----------------------------------------------------------------------------------------------
# GAE
# ----------------------------------------------------------------------------------------------
def reference_advantages(rewards, values, terminated, truncated, final_values, next_value, gamma, lam):
    """Direct sum A_t = sum_l (gamma lam)^l delta_{t+l} within each episode; the TD error at an episode's
    last step bootstraps from V(final_obs) when truncated and from nothing when terminated."""
    T, N = rewards.shape
    adv = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            total, k = 0.0, t
            while True:
                if terminated[k, n]:
                    delta, stop = rewards[k, n] - values[k, n], True
                elif truncated[k, n]:
                    delta, stop = rewards[k, n] + gamma * final_values[k, n] - values[k, n], True
                elif k == T - 1:
                    delta, stop = rewards[k, n] + gamma * next_value[n] - values[k, n], True
                else:
                    delta, stop = rewards[k, n] + gamma * values[k + 1, n] - values[k, n], False
                total += (gamma * lam) ** (k - t) * delta
                if stop:
                    break
                k += 1
            adv[t, n] = total
    return adv


def test_gae_matches_reference_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    T, N, gamma, lam = 9, 3, 0.99, 0.95
    rewards, values = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    final_values, next_value = rng.normal(size=(T, N)) * 10, rng.normal(size=N)
    terminated = np.zeros((T, N), bool)
    truncated = np.zeros((T, N), bool)
    terminated[2, 0] = terminated[8, 2] = True  # env 2 terminates at the rollout's last step
    truncated[5, 0] = truncated[3, 1] = truncated[4, 2] = True
    ref = reference_advantages(rewards, values, terminated, truncated, final_values, next_value, gamma, lam)
    boot = rewards + gamma * final_values * truncated  # the caller's time-limit bootstrapping
    t = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    adv, ret = compute_gae(t(boot), t(values), t(terminated | truncated), t(next_value), gamma, lam)
    np.testing.assert_allclose(adv.numpy(), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret.numpy(), ref + values, rtol=1e-5, atol=1e-5)
    # termination: nothing after step 8 of env 2 leaks in (next_value is ignored there)
    assert adv[8, 2].item() == pytest.approx(rewards[8, 2] - values[8, 2], abs=1e-5)


def test_gae_single_step_by_hand():
    adv, ret = compute_gae(torch.tensor([[1.0]]), torch.tensor([[0.5]]), torch.tensor([[0.0]]),
                           torch.tensor([2.0]), 0.9, 0.8)
    assert adv.item() == pytest.approx(1.0 + 0.9 * 2.0 - 0.5)
    assert ret.item() == pytest.approx(1.0 + 0.9 * 2.0)


# ----------------------------------------------------------------------------------------------
# Agent and update
# ----------------------------------------------------------------------------------------------
def test_agent_heads_and_normalisers_in_state_dict():
    box = Agent(10, gym.spaces.Box(-1, 1, (9,)), hidden=(16, 16))
    a, logp, ent, v = box.get_action_and_value(torch.randn(5, 10))
    assert a.shape == (5, 9) and logp.shape == ent.shape == v.shape == (5,)
    assert torch.allclose(box.actor_logstd, torch.zeros(9))
    assert {"obs_rms.mean", "obs_rms.var", "value_rms.mean", "value_rms.var"} <= set(box.state_dict())
    disc = Agent(4, gym.spaces.Discrete(4), hidden=(8,), normalize_obs=False)
    a, logp, ent, v = disc.get_action_and_value(torch.randn(6, 4))
    assert a.dtype == torch.long and logp.shape == (6,)
    same = disc.get_action_and_value(torch.randn(6, 4), action=a.float())[0]  # maze stores actions as floats
    assert torch.equal(same, a.float())


def test_separate_critic_keeps_the_value_loss_out_of_the_policy_trunk():
    """--separate-critic (rl_games separate=True): the value loss moves only the critic's own trunk, the shared
    trunk gets it; the shared agent's parameters (and their initial values) are those of the release's."""
    obs, actions = torch.randn(8, 10), torch.randn(8, 9)
    for separate in (False, True):
        torch.manual_seed(0)
        agent = Agent(10, gym.spaces.Box(-1, 1, (9,)), hidden=(16, 16), separate_critic=separate)
        _, _, v, _ = agent(obs, actions)
        v.sum().backward()
        trunk_grad = sum(float(p.grad.abs().sum()) for p in agent.trunk.parameters() if p.grad is not None)
        assert (trunk_grad == 0.0) == separate
        if separate:
            assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.critic_trunk.parameters())
            assert torch.allclose(agent.get_value(obs), agent.denormalize_value(v.detach()))
        else:
            torch.manual_seed(0)
            shared = Agent(10, gym.spaces.Box(-1, 1, (9,)), hidden=(16, 16))
            assert agent.critic_trunk is None
            assert all(torch.equal(a, b) for a, b in zip(agent.state_dict().values(), shared.state_dict().values()))


def test_running_mean_std_matches_numpy():
    rms = ppo_stack.RunningMeanStd((3,))
    data = torch.randn(1000, 3) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0.0])
    for chunk in data.split(100):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean.numpy(), data.double().mean(0).numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(rms.var.numpy(), data.double().var(0, unbiased=False).numpy(), rtol=1e-3)


def test_ppo_update_improves_the_surrogate_and_value():
    torch.manual_seed(0)
    agent = Agent(6, gym.spaces.Box(-1, 1, (2,)), hidden=(32, 32))
    opt = torch.optim.Adam(agent.parameters(), lr=3e-3)
    obs = torch.randn(512, 6)
    with torch.no_grad():
        actions, logprobs, _, values = agent.get_action_and_value(obs)
    advantages = actions[:, 0] - actions[:, 0].mean()  # reward larger first action components
    returns = obs[:, 0] * 3.0
    batch = dict(obs=obs, actions=actions, logprobs=logprobs, values=values, advantages=advantages, returns=returns)
    stats = ppo_update(agent, opt, batch, PPOConfig(update_epochs=8, minibatch_size=128))
    assert stats["num_minibatches"] == 4 and math.isfinite(stats["approx_kl"]) and stats["approx_kl"] > 0
    with torch.no_grad():
        _, new_logp, _, new_values = agent.get_action_and_value(obs, action=actions)
    # the policy moved toward actions with positive advantage, and the value toward the returns
    assert ((new_logp - logprobs) * advantages).mean() > 0
    assert ((new_values - returns) ** 2).mean() < ((values - returns) ** 2).mean()


@pytest.mark.parametrize("kl_threshold, factor", [(1e-12, 1 / 1.5 ** 3), (1e3, 1.5 ** 3)])
def test_adaptive_kl_schedule_changes_lr_once_per_epoch(kl_threshold, factor):
    torch.manual_seed(0)
    agent = Agent(6, gym.spaces.Box(-1, 1, (2,)), hidden=(16,))
    opt = torch.optim.Adam(agent.parameters(), lr=1e-3)
    obs = torch.randn(64, 6)
    with torch.no_grad():
        actions, logprobs, _, values = agent.get_action_and_value(obs)
    batch = dict(obs=obs, actions=actions, logprobs=logprobs, values=values, advantages=torch.randn(64),
                 returns=torch.randn(64))
    stats = ppo_update(agent, opt, batch, PPOConfig(update_epochs=3, minibatch_size=16, kl_threshold=kl_threshold))
    assert stats["learning_rate"] == pytest.approx(1e-3 * factor)
    ppo_update(agent, opt, batch, PPOConfig(update_epochs=3, minibatch_size=16))  # no threshold: lr stays
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3 * factor)


# ----------------------------------------------------------------------------------------------
# Curriculum
# ----------------------------------------------------------------------------------------------
def test_stage_curriculum_window_and_threshold():
    c = StageCurriculum(stage=1, max_stage=2, window=4, threshold=0.75)
    c.record(torch.tensor([1.0, 1.0, 1.0]), torch.tensor([1.0, 1.0, 1.0]))
    assert not c.maybe_advance()  # window not full yet
    c.record(torch.tensor([2.0, 1.0, 1.0]), torch.tensor([1.0, 0.0, 0.0]))  # stage-2 episode ignored
    assert c.success_rate == pytest.approx(0.5) and not c.maybe_advance()  # last 4: 1, 1, 0, 0
    c.record(torch.tensor([1.0, 1.0]), torch.tensor([1.0, 1.0]))
    assert c.success_rate == pytest.approx(0.5)  # 0, 0, 1, 1
    c.record(torch.tensor([1.0]), torch.tensor([1.0]))  # 0, 1, 1, 1
    assert c.maybe_advance() and c.stage == 2 and len(c.successes) == 0
    c.record(torch.tensor([1.0] * 4 + [2.0] * 4), torch.ones(8))  # late stage-1 episodes do not count
    assert c.maybe_advance() is False and c.stage == 2  # the last stage is final


def test_stage_advance_driven_by_stub_env(tmp_path):
    # stage 1 always succeeds after 3 steps, stage 2 never: one advance, as soon as num_envs stage-1
    # episodes have finished, and none after
    args = tiny_args(tmp_path, num_envs=8, minibatch_size=32, total_timesteps=5 * 8 * 8, num_objects=3)
    out = train(args, env_fn=fake_env_fn({1: 1.0, 2: 0.0, 3: 0.0}))
    stages = [r["stage"] for r in out["history"]]
    assert stages == [1, 2, 2, 2, 2]
    assert out["history"][0]["success_window"] == 1.0
    assert out["history"][-1]["success_stage_2"] == 0.0  # the env really switched to stage 2
    # a success rate below the threshold never advances
    args = dataclasses.replace(args, run_name="below")
    out = train(args, env_fn=fake_env_fn({1: 0.5, 2: 0.0, 3: 0.0}))
    assert {r["stage"] for r in out["history"]} == {1}
    assert 0.2 < out["history"][-1]["success_window"] < 0.8


def test_max_stage_ends_the_curriculum(tmp_path):
    args = tiny_args(tmp_path, num_envs=8, minibatch_size=32, total_timesteps=3 * 8 * 8, max_stage=2)
    out = train(args, env_fn=fake_env_fn({1: 1.0, 2: 1.0, 3: 1.0}))
    assert [r["stage"] for r in out["history"]] == [1, 2, 2]


def test_horizon_curriculum_scales_h_and_episode_length(tmp_path):
    args = tiny_args(tmp_path, num_envs=8, minibatch_size=32, horizon_curriculum=4, num_objects=2,
                     total_timesteps=4 * 8 + 3 * 8 * 8)
    out = train(args, env_fn=fake_env_fn({1: 1.0, 2: 0.0}))
    assert [(r["stage"], r["horizon"], r["episode_length_limit"]) for r in out["history"]][:2] == [(1, 4, 4), (2, 8, 8)]


def test_baselines_have_no_stage_curriculum(tmp_path):
    args = tiny_args(tmp_path, curriculum="staggered", num_objects=3)
    out = train(args, env_fn=fake_env_fn({1: 1.0, 2: 1.0, 3: 1.0}))
    assert [r["stage"] for r in out["history"]] == [3, 3]


# ----------------------------------------------------------------------------------------------
# Training run, checkpoints, resume
# ----------------------------------------------------------------------------------------------
def read_scalars(run_dir: Path) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_tiny_run_with_stack_env_writes_events_and_checkpoint(tmp_path):
    args = tiny_args(tmp_path, hidden=(64, 64), minibatch_size=16, update_epochs=2)
    out = train(args)  # the real StackEnv, 4 envs, H 8, 2 updates
    run_dir = out["run_dir"]
    assert glob.glob(str(run_dir / "events.out.tfevents.*"))
    scalars = read_scalars(run_dir)
    from stack_env import StackEnv

    terms = StackEnv(1).reward_scales
    expected = {"charts/SPS", "charts/env_SPS", "charts/horizon", "curriculum/stage", "losses/policy_loss",
                "losses/value_loss", "losses/approx_kl", "losses/clipfrac", "losses/explained_variance",
                "charts/learning_rate", "charts/sim_resets", "charts/episodic_return", "charts/episodic_length",
                "charts/ee_to_object", "charts/success_stage_1"} | {f"reward/{k}" for k in terms}
    assert expected <= set(scalars), expected - set(scalars)
    assert len(scalars["losses/value_loss"]) == 2 and all(map(math.isfinite, scalars["losses/value_loss"]))
    assert scalars["charts/episodic_length"][0] == 8.0  # nothing succeeds in 8 random steps: truncation
    ckpt = torch.load(run_dir / "final.pt", weights_only=False)
    assert ckpt["global_step"] == 64 and ckpt["update"] == 2 and ckpt["curriculum"]["stage"] == 1
    agent = Agent(64, gym.spaces.Box(-1, 1, (9,)), hidden=(64, 64))
    agent.load_state_dict(ckpt["agent"])
    assert agent.obs_rms.count > 60  # the normaliser saw the 64 observations
    assert torch.equal(agent.actor_logstd, out["agent"].actor_logstd)


def test_seeded_runs_are_reproducible_with_stack_env(tmp_path):
    runs = [train(tiny_args(tmp_path, run_name=f"r{i}", seed=seed, hidden=(16,)))["agent"]
            for i, seed in enumerate((5, 5, 6))]
    assert torch.equal(flat_state(runs[0]), flat_state(runs[1]))
    assert not torch.equal(flat_state(runs[0]), flat_state(runs[2]))


def test_tiny_run_with_stub_env_logs_reward_terms(tmp_path):
    out = train(tiny_args(tmp_path), env_fn=fake_env_fn({1: 1.0, 2: 0.0, 3: 0.0}))
    scalars = read_scalars(out["run_dir"])
    assert {"reward/dist", "reward/bonus", "charts/success_stage_1", "curriculum/success_window"} <= set(scalars)
    assert (out["run_dir"] / "final.pt").exists() and (out["run_dir"] / "last.pt").exists()
    assert (out["run_dir"] / "best.pt").exists()


def test_progress_line_of_an_update_in_which_no_episode_ended(tmp_path, capsys):
    # H 4 within 8-step episodes: every other update ends no episode (the first: the window is empty too); its
    # line says so rather than "nan"
    train(tiny_args(tmp_path, horizon=4, total_timesteps=4 * 4 * 4), env_fn=fake_env_fn({1: 0.0, 2: 0.0, 3: 0.0}))
    lines = [s for s in capsys.readouterr().out.splitlines() if s.startswith("[ppo] step")]
    assert len(lines) == 4 and "nan" not in "".join(lines)
    assert [s.split("ep_len ")[1].split(" |")[0] for s in lines] == ["-", "8.0", "-", "8.0"]
    assert lines[0].split("success ")[1].startswith("- (0 ep)")


def test_eval_counts_one_episode_per_env_and_ends_with_summary_line(tmp_path, capsys):
    env_fn = fake_env_fn({1: 1.0, 2: 0.0, 3: 0.0})  # stage 1 succeeds after 3 steps, stage 2 never
    out = train(tiny_args(tmp_path, num_envs=8, minibatch_size=32, total_timesteps=2 * 8 * 8), env_fn=env_fn)
    assert out["curriculum"].stage == 2
    args = ppo_cli.parse_args(["--eval", str(out["run_dir"] / "final.pt"), "--episodes", "10"])
    capsys.readouterr()
    results = ppo_eval.evaluate(args, env_fn=env_fn)
    assert {k: v[:3] for k, v in results.items()} == {1: (10, 10, 3.0), 2: (0, 10, 8.0), 3: (0, 10, 8.0)}
    assert all(math.isfinite(v[3]) and v[3] >= 0 for v in results.values())  # distance at the episodes' ends
    assert all(0 <= v[4] <= v[0] for v in results.values())  # set down: some of the successes
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == "success_rate: 0.00 (0/10) mean_length: 8.0"  # the checkpoint's stage, 2


def test_plot_writes_png(tmp_path):
    out = train(tiny_args(tmp_path, total_timesteps=3 * 8 * 4), env_fn=fake_env_fn())
    path = ppo_plot.plot_run(str(out["run_dir"]))
    assert path.exists() and path.stat().st_size > 10_000


def test_plot_of_a_run_of_one_update_draws_points_without_warnings(tmp_path):
    import warnings

    out = train(tiny_args(tmp_path, total_timesteps=8 * 4), env_fn=fake_env_fn())
    assert len(out["history"]) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib warns of singular limits when it must guess an axis' width
        assert ppo_plot.plot_run(str(out["run_dir"])).stat().st_size > 10_000


def test_plot_marks_the_settings_a_resume_changed(tmp_path):
    from ppo_plot import setting_changes

    out = train(tiny_args(tmp_path, total_timesteps=2 * 8 * 4, save_interval=1), env_fn=fake_env_fn())
    last = str(out["run_dir"] / "last.pt")
    more = ppo_cli.parse_args(["--resume", last, "--total-timesteps", str(3 * 8 * 4)])
    train(more, env_fn=fake_env_fn())  # nothing changed but the budget: no mark
    changed = ppo_cli.parse_args(["--resume", last, "--total-timesteps", str(4 * 8 * 4), "--box-to-goal-scale",
                                    "25", "--lr-schedule", "fixed"])
    train(changed, env_fn=fake_env_fn())
    assert setting_changes(str(out["run_dir"])) == [(3 * 8 * 4 + 8 * 4, "--box-to-goal-scale 25.0 --lr-schedule fixed")]


def test_a_setting_that_older_code_did_not_log_counts_as_changed_only_away_from_its_default():
    """A start by older code lacks a newer field: the next start's value is a change where it is not the trainer's
    default (str of Args()'s value, as the table logs it); a field the trainer no longer has compares with None / {}."""
    from ppo_plot import changed_settings, trainer_defaults

    defaults = trainer_defaults()
    assert defaults["start_snapshots_at"] == "sub-goal" and defaults["gamma"] == str(Args().gamma)
    before = {"gamma": "0.95"}
    assert changed_settings(before, {"gamma": "0.95", "start_snapshots_at": "sub-goal"}, defaults) == []
    assert changed_settings(before, {"gamma": "0.95", "start_snapshots_at": "placed"}, defaults) == [
        "--start-snapshots-at placed"]
    assert changed_settings(before, {"gamma": "0.99", "gone": "None", "gone_too": "3"}, defaults) == [
        "--gamma 0.99", "--gone-too 3"]


def test_plot_of_a_run_whose_window_was_empty_after_an_advance(tmp_path):
    # stage 1 always succeeds (3 steps), stage 2 never: after the advance no stage-2 episode ends within the
    # next rollout (H 8 < episode length 20), so the window is empty (not logged) for a while
    out = train(tiny_args(tmp_path, num_envs=8, minibatch_size=32, episode_length=20, total_timesteps=5 * 8 * 8),
                env_fn=fake_env_fn({1: 1.0, 2: 0.0, 3: 0.0}))
    assert [r["stage"] for r in out["history"]][-1] == 2
    assert any(not math.isfinite(r["success_window"]) for r in out["history"])
    assert ppo_plot.plot_run(str(out["run_dir"])).stat().st_size > 10_000


def flat_state(agent) -> torch.Tensor:
    return torch.cat([v.reshape(-1).double() for v in agent.state_dict().values()])


def test_switch_at_above_the_stage_threshold_switches_once_the_curriculum_moves_on():
    """--switch-at 0.95 with the stage threshold at 0.9: the advance at a window of 0.92 switches at once, not when
    the next stage's window is full."""
    args = Args(switch_at=0.95, switch={"ent_coef": 0.0})
    assert not ppo_stack.switched(args, (1, 0.92), 1) and ppo_stack.switched(args, (1, 0.92), 2)
    assert ppo_stack.switched(args, (1, 0.95), 1) and not ppo_stack.switched(args, (-1, -1.0), 1)
    assert not ppo_stack.switched(Args(), (2, 1.0), 2)  # no --switch-at: never
    assert ppo_stack.switched(dataclasses.replace(args, start_stage=2), (2, 0.95), 2)
    assert not ppo_stack.switched(dataclasses.replace(args, start_stage=2), (2, 0.5), 2)


def test_episode_means_skip_the_unknown_distances_of_a_diverged_episode():
    """A diverged simulation's episode reads NaN distances (stack_env: unknown); the logged means are those of the
    other episodes, and that episode still counts for success and the stage window."""
    run = types.SimpleNamespace(curriculum=ppo_stack.StageCurriculum(1, 3, window=4, threshold=0.9))
    keys = ["_t", "r", "l", "success", "stage", "ee_to_object"]
    rows = torch.tensor([[0, 5.0, 10, 1, 1, 0.1], [1, 3.0, 20, 0, 1, math.nan], [2, 1.0, 30, 0, 1, 0.3]])
    out = ppo_stack.episode_stats(run, {"episodes": rows, "episode_keys": keys, "sim_resets": 1})
    assert out["ee_to_object"] == pytest.approx(0.2) and out["r"] == pytest.approx(3.0)
    assert out["success_stage_1"] == pytest.approx(1 / 3) and out["window_episodes"] == 3 and out["sim_resets"] == 1


def test_switch_at_a_success_level_changes_the_loss_and_the_reward_from_the_next_update(tmp_path):
    common = dict(num_envs=8, minibatch_size=32, stage_window=8, stage_threshold=0.99, ent_coef=0.01, switch_at=0.4,
                  switch={"ent_coef": 0.0, "goal_achieved_scale": 1000.0, "gamma": 0.9}, total_timesteps=4 * 8 * 8)
    envs = []
    env_fn = lambda *a, **kw: envs.append(fake_env_fn({1: 0.5, 2: 0.0, 3: 0.0})(*a, **kw)) or envs[-1]  # noqa: E731
    seen, bootstrap = [], []  # the gamma each update's GAE used, and the one its rollout's truncations used
    real_gae, real_rollout = ppo_stack.compute_gae, ppo_stack.collect_rollout
    with unittest.mock.patch.object(ppo_stack, "compute_gae", lambda *a: seen.append(a[4]) or real_gae(*a)), \
            unittest.mock.patch.object(ppo_stack, "collect_rollout",
                                       lambda *a: bootstrap.append(a[4].gamma) or real_rollout(*a)):
        out = train(tiny_args(tmp_path, run_name="on", **common), env_fn=env_fn)
    best, expected = (-1, -1.0), []
    for r in out["history"]:  # oracle: switched from the update after a full window first reached 0.4
        expected.append(best >= (1, 0.4))
        if r["window_full"]:
            best = max(best, (r["stage"], r["success_window"]))
    assert [bool(r["switched"]) for r in out["history"]] == expected and expected[0] is False and expected[-1]
    assert [r["ent_coef"] for r in out["history"]] == [0.0 if e else 0.01 for e in expected]
    assert seen == bootstrap == [0.9 if e else Args.gamma for e in expected]
    first = expected.index(True)  # the env's reward changed once, before that update's rollout
    lambdas = ppo_stack.reward_overrides(dataclasses.replace(tiny_args(tmp_path), goal_achieved_scale=1000.0))
    assert envs[0].scale_changes == [(first * 8, lambdas)]
    on_at = out["history"][first]["global_step"]  # the curves mark it
    assert ppo_plot.switch_marks(*zip(*[(r["global_step"], r["switched"]) for r in out["history"]])) == [(on_at, "--switch")]
    resumed = ppo_cli.parse_args(["--resume", str(out["run_dir"] / "last.pt"), "--total-timesteps", str(5 * 8 * 8)])
    assert [r["switched"] for r in train(resumed, env_fn=env_fn)["history"]] == [1.0]  # a resumed run switches again
    assert envs[1].scale_changes == [(0, lambdas)]
    never = train(tiny_args(tmp_path, run_name="never", **common), env_fn=fake_env_fn({1: 0.0, 2: 0.0, 3: 0.0}))
    assert [r["ent_coef"] for r in never["history"]] == [0.01] * 4
    for kw, message in ((dict(switch_at=0.0), "--switch-at 0.0: must be a success level in"),
                        (dict(switch={"learning_rate": 1e-4}), "--switch learning_rate: not a setting it may change"),
                        (dict(switch={"gamma": 1.5}), "--switch: --gamma 1.5: must be finite and in (0, 1]"),
                        (dict(switch_at=None), "--switch ent_coef 0 goal_achieved_scale 1000 gamma 0.9 needs")):
        with pytest.raises(ValueError, match=re.escape(message)):
            ppo_stack.validate(tiny_args(tmp_path, **{**common, **kw}))


def test_env_reward_scales_changed_mid_run_give_the_rewards_of_an_env_built_with_them():
    from stack_env import StackEnv

    actions = 2 * torch.rand(6, 4, 9, generator=torch.Generator().manual_seed(0)) - 1

    def rewards(compiled=False, scales=None, switch_after=None):
        env = StackEnv(4, 3, seed=0, nthread=1, episode_length=50, active_objects=1, compile=compiled,
                       reward_scales=scales)
        env.reset(seed=0)
        out = []
        for t, a in enumerate(actions):
            if t == switch_after:
                env.set_reward_scales({"ee_to_box": 50.0})
            out.append(env.step(a)[1])
        return torch.stack(out)

    paper, tenfold = rewards(), rewards(scales={"ee_to_box": 50.0})  # ten times the paper's lambda
    assert (tenfold < paper - 1.0).all()  # the term is large here: a switch that did nothing would show
    for compiled in (False, True):  # the compiled step reads the scales' tensor, changed in place
        switched = rewards(compiled, switch_after=3)
        assert torch.allclose(switched[:3], paper[:3], atol=1e-3) and torch.allclose(switched[3:], tenfold[3:], atol=1e-3)


def test_resume_matches_uninterrupted_run(tmp_path):
    env_fn = fake_env_fn({1: 0.9, 2: 0.5, 3: 0.5})
    common = dict(num_envs=8, minibatch_size=16, total_timesteps=6 * 8 * 8, stage_threshold=0.8)
    full = train(tiny_args(tmp_path, run_name="full", **common), env_fn=env_fn)
    half = train(tiny_args(tmp_path, run_name="half", **dict(common, total_timesteps=3 * 8 * 8)), env_fn=env_fn)
    ckpt = half["run_dir"] / "final.pt"
    args = ppo_cli.parse_args(["--resume", str(ckpt), "--total-timesteps", str(6 * 8 * 8)])
    assert args.num_envs == 8 and args.hidden == (32, 32)  # settings come from the checkpoint
    resumed = train(args, env_fn=env_fn)
    assert not torch.equal(flat_state(half["agent"]), flat_state(full["agent"]))
    assert torch.equal(flat_state(resumed["agent"]), flat_state(full["agent"]))
    assert resumed["curriculum"].state_dict() == full["curriculum"].state_dict()
    assert [r["global_step"] for r in resumed["history"]] == [r["global_step"] for r in full["history"][3:]]


def test_resuming_a_checkpoint_older_than_its_runs_newest_is_refused(tmp_path):
    """--resume of an older checkpoint in a run directory (best.pt, say) would overwrite the newer last.pt and
    final.pt: refused in one line, before any work; the same checkpoint in a folder of its run's name elsewhere
    resumes."""
    env_fn = fake_env_fn()
    short = train(tiny_args(tmp_path, run_name="long", total_timesteps=2 * 8 * 4), env_fn=env_fn)
    early = short["run_dir"] / "early.pt"
    shutil.copy(short["run_dir"] / "final.pt", early)  # the run at step 64, then on to 128
    train(ppo_cli.parse_args(["--resume", str(short["run_dir"] / "final.pt"), "--total-timesteps", "128"]),
          env_fn=env_fn)
    before = {p.name: p.read_bytes() for p in short["run_dir"].glob("*.pt")}
    with pytest.raises(SystemExit, match=r"--resume .*early.pt: .*last.pt is newer \(step 128 against 64\)"):
        ppo_stack.main(["--resume", str(early), "--total-timesteps", "256"])
    assert {p.name: p.read_bytes() for p in short["run_dir"].glob("*.pt")} == before  # nothing written
    alone = tmp_path / "elsewhere" / "long"
    alone.mkdir(parents=True)
    shutil.copy(early, alone / "early.pt")
    more = train(ppo_cli.parse_args(["--resume", str(alone / "early.pt"), "--total-timesteps", "128"]), env_fn=env_fn)
    assert [r["global_step"] for r in more["history"]] == [96, 128]


def test_resume_keeps_an_adapted_learning_rate_and_may_set_a_new_one(tmp_path):
    env_fn = fake_env_fn()
    common = dict(lr_schedule="adaptive", kl_threshold=0.01, total_timesteps=4 * 8 * 4)  # KL below: the rate rises
    full = train(tiny_args(tmp_path, run_name="full", **common), env_fn=env_fn)
    half = train(tiny_args(tmp_path, run_name="half", **dict(common, total_timesteps=2 * 8 * 4)), env_fn=env_fn)
    assert half["history"][-1]["learning_rate"] != Args().learning_rate  # the schedule moved the rate
    copy = tmp_path / "copy" / "half"  # a copy of the run in a folder of its name
    shutil.copytree(half["run_dir"], copy)
    resumed = train(ppo_cli.parse_args(["--resume", str(half["run_dir"] / "final.pt"), "--total-timesteps", "128"]),
                    env_fn=env_fn)
    assert torch.equal(flat_state(resumed["agent"]), flat_state(full["agent"]))  # the adapted rate was kept
    fixed = train(ppo_cli.parse_args(["--resume", str(copy / "final.pt"), "--total-timesteps", "128",
                                        "--lr-schedule", "fixed", "--learning-rate", "1e-4"]), env_fn=env_fn)
    assert [r["learning_rate"] for r in fixed["history"]] == [1e-4, 1e-4]  # a new rate from the first update


def test_resume_matches_uninterrupted_run_with_stack_env(tmp_path):
    common = dict(hidden=(64, 64), minibatch_size=16)
    full = train(tiny_args(tmp_path, run_name="full", total_timesteps=4 * 8 * 4, **common))
    half = train(tiny_args(tmp_path, run_name="half", total_timesteps=2 * 8 * 4, **common))
    args = ppo_cli.parse_args(["--resume", str(half["run_dir"] / "final.pt"), "--total-timesteps", "128"])
    resumed = train(args)
    assert torch.equal(flat_state(resumed["agent"]), flat_state(full["agent"]))


def test_stop_request_saves_last_checkpoint(tmp_path, monkeypatch):
    calls = {"n": 0}
    orig = ppo_stack.ppo_update

    def update_then_ctrl_c(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C during the second update
        return orig(*a, **k)

    monkeypatch.setattr(ppo_stack, "ppo_update", update_then_ctrl_c)
    out = train(tiny_args(tmp_path, total_timesteps=10 * 8 * 4), env_fn=fake_env_fn())
    assert len(out["history"]) == 2  # finished the update in progress, then stopped
    ckpt = torch.load(out["run_dir"] / "last.pt", weights_only=False)
    assert ckpt["update"] == 2 and not (out["run_dir"] / "final.pt").exists()


def _dead_pid() -> int:
    """The id of a process that has ended (a child waited for)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_checkpoint_resumes_only_in_its_own_runs_folder(tmp_path, capsys):
    """A checkpoint copied into another run's folder would, resumed there, overwrite that run's last.pt and
    final.pt and mix the two runs' events: refused in one line, nothing written; a checkpoint that records no run
    name (older code) is refused beside another run's checkpoints and resumes in a folder of its own."""
    env_fn = fake_env_fn()
    a = train(tiny_args(tmp_path, run_name="A", total_timesteps=8 * 8), env_fn=env_fn)["run_dir"]
    b = train(tiny_args(tmp_path, run_name="B", total_timesteps=8 * 8), env_fn=env_fn)["run_dir"]
    shutil.copy(a / "last.pt", b / "other.pt")
    before = {p.name: p.read_bytes() for p in b.iterdir()}
    with pytest.raises(SystemExit, match=r"--resume .*B/other.pt: this checkpoint is run A's, and .*B is not that "
                                         r"run's folder .*--init-from"):
        ppo_stack.main(["--resume", str(b / "other.pt"), "--total-timesteps", "128"])
    assert {p.name: p.read_bytes() for p in b.iterdir()} == before  # nothing written
    old = torch.load(a / "last.pt", weights_only=False)
    old["args"].pop("run_name")  # a checkpoint of code that recorded no run name
    torch.save(old, b / "other.pt")
    with pytest.raises(SystemExit, match=r"B/last.pt beside it is run B's, not this checkpoint's run \(None\)"):
        ppo_stack.main(["--resume", str(b / "other.pt"), "--total-timesteps", "128"])
    alone = tmp_path / "alone"
    alone.mkdir()
    torch.save(old, alone / "old.pt")
    more = train(ppo_cli.parse_args(["--resume", str(alone / "old.pt"), "--total-timesteps", "128"]), env_fn=env_fn)
    assert [r["global_step"] for r in more["history"]] == [96, 128] and (alone / "final.pt").exists()


def test_resuming_beside_a_broken_checkpoint_names_the_broken_one(tmp_path):
    out = train(tiny_args(tmp_path, total_timesteps=8 * 8), env_fn=fake_env_fn())
    last = out["run_dir"] / "last.pt"
    last.write_bytes(last.read_bytes()[:100])
    final = out["run_dir"] / "final.pt"
    with pytest.raises(SystemExit) as e:
        ppo_stack.main(["--resume", str(final), "--total-timesteps", "128"])
    message = str(e.value)
    assert f"--resume {final}: {last} beside it (not the file passed) is broken: not a readable checkpoint" in message
    assert "move it out of" in message and len(message.splitlines()) == 1


def test_a_start_that_fails_leaves_its_name_free(tmp_path, monkeypatch, capsys):
    """Interrupted twice (KeyboardInterrupt) in its first update, before any checkpoint: one line, exit status 130,
    and nothing of the start is left, so the same --run-name starts; a folder holding only the events of a start
    whose process has ended is taken over, and one whose process is running is refused."""
    runs = tmp_path / "runs"
    argv = ["--num-envs", "2", "--horizon", "8", "--episode-length", "8", "--total-timesteps", "32",
            "--minibatch-size", "8", "--hidden", "16", "16", "--torch-threads", "1", "--env-threads", "1",
            "--runs-dir", str(runs), "--run-name", "crash"]

    def ctrl_c_twice(*a, **k):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(ppo_stack, "ppo_update", ctrl_c_twice)
        with pytest.raises(SystemExit) as e:
            ppo_stack.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 130 and len(err) == 1 and "interrupted; no checkpoint had been saved" in err[0], err
    assert not runs.exists()  # nothing blocks the name
    stale = runs / "crash" / f"events.out.tfevents.1700000000.{socket.gethostname()}.{_dead_pid()}.0"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"")
    ppo_stack.main(argv)  # takes the folder over
    assert "took over the folder of a start that saved no checkpoint" in capsys.readouterr().out
    assert not stale.exists() and (runs / "crash" / "final.pt").exists()
    live = runs / "live" / f"events.out.tfevents.1700000000.{socket.gethostname()}.{os.getppid()}.0"
    live.parent.mkdir()
    live.write_bytes(b"")
    with pytest.raises(SystemExit, match=f"live holds the events of a start with no checkpoint yet .*process "
                                         f"{os.getppid()}, which is running"):
        ppo_stack.main(argv[:-1] + ["live"])
    assert [p.name for p in live.parent.iterdir()] == [live.name]


def test_a_diverging_run_stops_and_keeps_its_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    """A non-finite update (here: the third, made so by hand) stops the run with one line naming the update and
    the value, exit status 1, before anything of it is saved: last.pt stays the second update's, finite."""
    orig = ppo_stack.ppo_update

    def diverge_third(model, optimizer, batch, cfg):
        stats = orig(model, optimizer, batch, cfg)
        if optimizer.state[next(iter(model.parameters()))]["step"] >= 3 * cfg.update_epochs:
            with torch.no_grad():
                next(iter(model.parameters())).fill_(float("nan"))
        return stats

    monkeypatch.setattr(ppo_stack, "ppo_update", diverge_third)
    args = tiny_args(tmp_path, total_timesteps=10 * 8 * 4, save_interval=1, minibatch_size=32)
    with pytest.raises(ppo_stack.ppo_io.TrainingDiverged, match=r"training diverged at update 3 \(step 96\): the "
                                                                r"network's actor_logstd is not finite"):
        train(args, env_fn=fake_env_fn())
    last = torch.load(tmp_path / "runs" / "tiny" / "last.pt", weights_only=False)
    assert last["update"] == 2 and all(torch.isfinite(v).all() for v in last["agent"].values())
    argv = ["--num-envs", "2", "--horizon", "8", "--episode-length", "8", "--total-timesteps", "80", "--save-interval",
            "1", "--minibatch-size", "16", "--hidden", "16", "16", "--torch-threads", "1", "--env-threads", "1",
            "--runs-dir", str(tmp_path / "cli"), "--run-name", "d"]
    with pytest.raises(SystemExit) as e:  # the command line: one line, where the run stands
        ppo_stack.main(argv)
    message = str(e.value)
    assert message.startswith("ppo_stack.py: error: training diverged at update 3 (step 48)") and "\n" not in message
    assert f"{tmp_path / 'cli' / 'd' / 'last.pt'} (step 32), is kept: continue with --resume" in message
    assert torch.load(tmp_path / "cli" / "d" / "last.pt", weights_only=False)["update"] == 2


def test_a_stopped_run_exits_130_and_a_finished_one_0(tmp_path, monkeypatch):
    """Ctrl-C during an update: the run saves last.pt and exits with status 130 (not finished); run to its end,
    0."""
    orig = ppo_stack.ppo_update

    def ctrl_c_once(*a, **k):
        monkeypatch.setattr(ppo_stack, "ppo_update", orig)
        os.kill(os.getpid(), signal.SIGINT)
        return orig(*a, **k)

    monkeypatch.setattr(ppo_stack, "ppo_update", ctrl_c_once)
    argv = ["--num-envs", "2", "--horizon", "8", "--episode-length", "8", "--total-timesteps", "64",
            "--minibatch-size", "8", "--hidden", "16", "16", "--torch-threads", "1", "--env-threads", "1",
            "--runs-dir", str(tmp_path), "--run-name", "stop"]
    with pytest.raises(SystemExit) as e:
        ppo_stack.main(argv)
    assert e.value.code == 130 and (tmp_path / "stop" / "last.pt").exists()
    assert not (tmp_path / "stop" / "final.pt").exists()
    ppo_stack.main(["--resume", str(tmp_path / "stop" / "last.pt")])  # on to the end: returns (exit status 0)
    assert (tmp_path / "stop" / "final.pt").exists()


def test_checkpoint_contents_are_checked_where_they_are_read(tmp_path):
    """A file with a checkpoint's keys but the wrong contents: one line naming the file and what is wrong, from
    the loader (every flag and tool) and from the network check."""
    out = train(tiny_args(tmp_path, total_timesteps=8 * 8), env_fn=fake_env_fn())
    good = torch.load(out["run_dir"] / "last.pt", weights_only=False)
    cases = {"args": (dict(good, args="x"), "its args are not a dict of settings"),
             "nan": (dict(good, agent={k: v * float("nan") if v.is_floating_point() else v
                                       for k, v in good["agent"].items()}), "its network holds non-finite values"),
             "stage": (dict(good, curriculum={"stage": 0, "successes": []}), "its curriculum is damaged"),
             "steps": ({k: v for k, v in good.items() if k != "global_step"}, "its global_step is missing"),
             "opt": (dict(good, optimizer={"state": {}}), "its optimizer state is damaged")}
    for name, (ckpt, message) in cases.items():
        torch.save(ckpt, tmp_path / f"{name}.pt")
        with pytest.raises(ValueError, match=f"--resume {tmp_path / name}.pt: .*{message}"):
            ppo_stack.ppo_io.load_checkpoint(str(tmp_path / f"{name}.pt"), "--resume")
    agent = ppo_stack.make_agent(Args(hidden=(32, 32)), FakeStackEnv(1))
    assert ppo_stack.ppo_io.fit_problem(agent, good["agent"]) is None
    assert ppo_stack.ppo_io.optimizer_problem(agent, good["optimizer"]) is None
    other = ppo_stack.make_agent(Args(hidden=(32, 16)), FakeStackEnv(1))
    assert "trunk.2.weight is [32, 32]; these settings' network has [16, 32]" in ppo_stack.ppo_io.fit_problem(
        other, good["agent"])
    assert "does not fit its network" in ppo_stack.ppo_io.optimizer_problem(other, good["optimizer"])



@pytest.fixture(scope="module")
def damaged(tmp_path_factory):
    """Files a hostile round feeds the command lines: two real (tiny) runs A and B with A's checkpoint copied into B's
    folder, a run D whose last.pt is cut short, checkpoint-shaped files with the wrong contents (in a folder of run
    A's name, so that a resume reaches them), a folder whose events hold no update, a sweep.csv with a corrupt row."""
    root = tmp_path_factory.mktemp("damaged")
    small = dict(num_envs=2, minibatch_size=8, total_timesteps=16, hidden=(16, 16))
    runs = {name: train(tiny_args(root, run_name=name, **small))["run_dir"] for name in ("A", "B", "D")}
    shutil.copy(runs["A"] / "last.pt", runs["B"] / "other.pt")
    last = runs["D"] / "last.pt"
    last.write_bytes(last.read_bytes()[:1000])
    good = torch.load(runs["A"] / "final.pt", weights_only=False)
    home = root / "home" / "A"
    home.mkdir(parents=True)
    for name, ckpt in {"argsstr": dict(good, args="x"),
                       "nan": dict(good, agent={k: v * float("nan") if v.is_floating_point() else v
                                                for k, v in good["agent"].items()}),
                       "badshape": dict(good, agent={**good["agent"], "trunk.0.weight": torch.zeros(3, 3)}),
                       "nostep": {k: v for k, v in good.items() if k != "global_step"}}.items():
        torch.save(ckpt, home / f"{name}.pt")
    from torch.utils.tensorboard import SummaryWriter
    writer = SummaryWriter(str(root / "runs" / "E"))  # a start that logged its settings and no update
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n|seed|1|")
    writer.close()
    (root / "sweep").mkdir()
    row = "0,False,,18,4096,0.0,False,0 1,,1.0,4096,16,0,0.3"
    (root / "sweep" / "sweep.csv").write_text(",".join(maze_toy_fields()) + f"\n12,{row}\nxx,{row}\n")
    return root


def maze_toy_fields() -> list[str]:
    sys.path.insert(0, str(REPO))
    import maze_toy  # noqa: PLC0415
    return maze_toy.CSV_FIELDS


@pytest.mark.parametrize("argv, message", [
    (["ppo_stack.py", "--resume", "{F}/runs/B/other.pt"], "this checkpoint is run A's, and {F}/runs/B is not"),
    (["ppo_stack.py", "--resume", "{F}/runs/D/final.pt"], "{F}/runs/D/last.pt beside it (not the file passed) is"),
    (["ppo_stack.py", "--eval", "{F}/home/A/argsstr.pt"], "argsstr.pt: not a checkpoint of ppo_stack.py (its args"),
    (["ppo_stack.py", "--eval", "{F}/home/A/badshape.pt"], "badshape.pt: its network does not fit its settings"),
    (["ppo_stack.py", "--resume", "{F}/home/A/badshape.pt"], "badshape.pt: its network does not fit its settings"),
    (["ppo_stack.py", "--resume", "{F}/home/A/nostep.pt"], "nostep.pt: cannot be resumed: its global_step is"),
    (["ppo_stack.py", "--init-from", "{F}/home/A/nan.pt", "--runs-dir", "{F}/runs"], "its network holds non-finite"),
    (["ppo_stack.py", "--plot", "{F}/runs/E"], "--plot {F}/runs/E: its events hold no training update"),
    (["ppo_plot.py", "{F}/runs/E"], "ppo_plot.py: error: {F}/runs/E: its events hold no training update"),
    (["tools/success_by_height.py", "{F}/home/A/badshape.pt"], "CHECKPOINT {F}/home/A/badshape.pt: its network does"),
    (["tools/grasp_probe.py", "{F}/missing.pt"], "CHECKPOINT {F}/missing.pt: checkpoint does not exist"),
    (["tools/bench.py", "--resume", "{F}/home/A/badshape.pt"], "bench.py: error: --resume {F}/home/A/badshape.pt: its"),
    (["maze_toy.py", "sweep", "--out", "{F}/sweep", "--horizons", "12", "--seeds", "1", "--budget", "4096",
      "--num-envs", "16"], "{F}/sweep/sweep.csv line 3: not a run's row"),
])
def test_damaged_files_get_one_line_errors(damaged, tmp_path, argv, message):
    """Through the real entry points: a non-zero exit, one line naming the file and what is wrong, no traceback, and
    nothing written (the files as they were, nothing in the working folder)."""
    def files():
        return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in damaged.rglob("*")}

    before = files()
    r = subprocess.run([sys.executable, str(REPO / argv[0]), *(a.format(F=damaged) for a in argv[1:])], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(lines) == 1, r.stderr
    assert message.format(F=damaged) in lines[0], lines[0]
    assert files() == before and not any(tmp_path.iterdir())



# ----------------------------------------------------------------------------------------------
# Arguments
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, message", [
    (["--horizon", "200"], "--horizon 200, which exceeds the episode length 150"),
    (["--num-objects", "7"], "--num-objects 7: must be 1 to 6"),
    (["--num-objects", "0"], "--num-objects 0: must be 1 to 6"),
    (["--start-stage", "4"], "--start-stage 4: must be 1 to --num-objects (3)"),
    (["--curriculum", "absolute", "--start-stage", "2"], "only the staged curricula"),
    (["--start-stage", "2", "--max-stage", "1"], "--max-stage 1: must be from the start stage (2)"),
    (["--horizon-curriculum", "60", "--fixed-episode-length"], "gives H = 180 at stage 3"),
    (["--minibatch-size", "100000"], "--minibatch-size 100000: must be from 1 to the rollout"),
    (["--stage-threshold", "1.5"], "--stage-threshold 1.5: must be in (0, 1]"),
    (["--video", "x.mp4"], "--video x.mp4 needs --eval PATH"),
    (["--num-envs", "0"], "--num-envs 0: must be >= 1"),
    (["--resume", "/nonexistent.pt"], "does not exist"),
    (["--eval", "/"], "--eval /: is a directory"),
    (["--plot", "/"], "--plot /: not a run directory (no TensorBoard events in it)"),
    (["--eval", __file__], "not a readable checkpoint"),
    (["--gamma", "2"], "--gamma 2.0: must be finite and in (0, 1]"),
    (["--gae-lambda", "-1"], "--gae-lambda -1.0: must be finite and in [0, 1]"),
    (["--clip-coef", "-1"], "--clip-coef -1.0: must be finite and > 0"),
    (["--max-grad-norm", "-5"], "--max-grad-norm -5.0: must be finite and > 0"),
    (["--learning-rate", "0"], "--learning-rate 0.0: must be finite and > 0"),
    (["--learning-rate", "nan"], "--learning-rate nan: must be finite"),
    (["--reward-multiplier", "nan"], "--reward-multiplier nan: must be finite"),
    (["--seed", "-5"], "--seed -5: must be >= 0"),
    (["--rollout-torch-threads", "-1"], "--rollout-torch-threads -1: must be >= 0"),
    (["--clip-observations", "0"], "--clip-observations 0.0: must be finite and > 0"),
    (["--grasp-scale", "-1"], "--grasp-scale -1.0: must be finite and >= 0"),
    (["--reward-scales", "grasp", "2"], "set this lambda with --grasp-scale"),
    (["--run-name", ".."], "--run-name '..': is not one plain folder name"),
    (["--run-name", "/tmp/elsewhere"], "--run-name '/tmp/elsewhere': is not one plain folder name"),
    (["--run-name", "a/b"], "--run-name 'a/b': is not one plain folder name"),
    (["--run-name", ""], "--run-name '': is empty"),
    (["--exp-name", "../x"], "--exp-name '../x': is not one plain folder name"),
    (["--runs-dir", ""], "--runs-dir '': must name a folder"),
    (["--init-logstd", "nan"], "--init-logstd nan: must be finite, from -10.0 to 5.0"),
    (["--init-logstd", "inf"], "--init-logstd inf: must be finite"),
    (["--init-logstd", "1000"], "--init-logstd 1000.0: must be finite, from -10.0 to 5.0"),
    (["--seed", str(2**32)], "--seed 4294967296: must be >= 0 and <= 4,294,967,295"),
    (["--switch-at", "0.5"], "--switch-at 0.5 needs --switch"),
    (["--episodes", "5"], "--episodes 5 needs --eval PATH"),
    (["--lr-schedule", "fixed", "--kl-threshold", "0.1"], "--kl-threshold 0.1 with --lr-schedule fixed"),
    (["--minibatch-size", "64", "--num-minibatches", "4"], "--num-minibatches 4 with --minibatch-size 64"),
    (["--plot", "/", "--num-envs", "5"], "--plot takes no other flags (it only draws a run's curves); drop --num-envs"),
])
def test_bad_arguments_raise_value_error(argv, message):
    with pytest.raises(ValueError) as e:
        ppo_cli.parse_args(argv)
    assert message in str(e.value)


@pytest.mark.parametrize("rollout_threads, expected", [(1, 1), (0, 2)])
def test_rollout_runs_at_its_own_torch_threads(tmp_path, rollout_threads, expected):
    """The environment steps at --rollout-torch-threads (0: as the update's), and the update's count comes back."""
    args = tiny_args(tmp_path, torch_threads=2, rollout_torch_threads=rollout_threads)
    env, seen = fake_env_fn()(args, args.num_envs, args.seed, "cpu", 1), []
    step = env.step
    env.step = lambda a: seen.append(torch.get_num_threads()) or step(a)
    agent, before = ppo_stack.make_agent(args, env), torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        ppo_stack.collect_rollout(agent, env, env.reset()[0], args.horizon, args, ppo_stack.ppo_io.Timer(torch.device("cpu")))
        assert seen == [expected] * args.horizon and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_unknown_choices_are_refused(capsys):
    allowed = "absolute, padded, fixed, staggered, permute"
    with pytest.raises(ValueError, match=f"--curriculum 'bogus': must be one of {allowed}"):
        ppo_stack.validate(Args(curriculum="bogus"))
    with pytest.raises(SystemExit) as e:  # on the command line tyro refuses it, listing the choices
        ppo_cli.parse_args(["--curriculum", "bogus"])
    err = capsys.readouterr().err
    assert e.value.code != 0 and "bogus" in err and "permute" in err
    r = subprocess.run([sys.executable, "ppo_stack.py", "--horizon", "200"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode != 0 and "ppo_stack.py: error: --horizon 200" in r.stderr


def test_presets_from_one_dataclass():
    paper = ppo_cli.parse_args(["--preset", "paper"])
    assert (paper.num_envs, paper.minibatch_size, paper.backend) == (16384, 32768, "warp")
    assert paper.learning_rate == Args().learning_rate  # everything else from Args
    assert ppo_cli.parse_args(["--preset", "paper", "--num-envs", "8192"]).num_envs == 8192
    assert ppo_cli.parse_args([]) == Args()
    # the network: the paper's 256-256-256 (one more layer for tetrominoes) in the paper preset and with --hidden None
    assert ppo_stack.default_hidden(paper) == (256, 256, 256) != ppo_stack.default_hidden(Args())
    release_net = ppo_cli.parse_args(["--hidden", "None", "--shapes", "tetrominoes"])
    assert release_net.hidden is None and ppo_stack.default_hidden(release_net) == (256,) * 4


# ----------------------------------------------------------------------------------------------
# torchrun: 2 processes on the CPU (gloo)
# ----------------------------------------------------------------------------------------------
TORCHRUN_SCRIPT = """
import os, sys, torch
sys.path.insert(0, {repo!r}); sys.path.insert(0, {tests!r})
import ppo_stack, test_ppo
rank = int(os.environ["RANK"])
for case, probs in {cases!r}.items():
    args = test_ppo.tiny_args(__import__("pathlib").Path({tmp!r}), num_envs=8, minibatch_size=32,
                              total_timesteps=4 * 8 * 8, run_name=case)
    env_fn = ppo_stack.make_env if probs is None else test_ppo.fake_env_fn(probs[rank])
    out = ppo_stack.train(args, env_fn=env_fn)
    torch.save({{"state": out["agent"].state_dict(), "stages": [r["stage"] for r in out["history"]]}},
               os.path.join({tmp!r}, f"{{case}}_rank{{rank}}.pt"))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_torchrun_keeps_ranks_identical(tmp_path):
    # One torchrun launch, several runs. ranks_disagree: alone, rank 0 (always succeeds) would advance
    # and rank 1 (never) would not; with the gathered window neither does.
    cases = {"both_succeed": [{1: 1.0, 2: 0.0, 3: 0.0}] * 2,
             "ranks_disagree": [{1: 1.0, 2: 0.0, 3: 0.0}, {1: 0.0, 2: 0.0, 3: 0.0}]}
    expected = {"both_succeed": [1, 2, 2, 2], "ranks_disagree": [1, 1, 1, 1]}
    cases["stack_env"], expected["stack_env"] = None, [1, 1, 1, 1]
    script = tmp_path / "ddp_run.py"
    script.write_text(TORCHRUN_SCRIPT.format(repo=str(REPO), tests=str(REPO / "tests"), tmp=str(tmp_path),
                                             cases=cases))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(free_port()), str(script)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        output = proc.communicate(timeout=240)[0]
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the workers too, not only torchrun
        pytest.fail("torchrun run timed out (ranks out of step in a collective?)")
    assert proc.returncode == 0, output[-5000:]
    for case in cases:
        res = [torch.load(tmp_path / f"{case}_rank{i}.pt", weights_only=False) for i in (0, 1)]
        for k, v in res[0]["state"].items():
            assert torch.equal(v, res[1]["state"][k]), (case, k)
        assert res[0]["stages"] == res[1]["stages"] == expected[case], case
        assert not torch.equal(res[0]["state"]["actor_logstd"], torch.zeros(9))  # it trained (log-std starts at 0)
        assert res[0]["state"]["obs_rms.count"] > 4 * 8 * 8 - 1  # normaliser saw both ranks' samples


# ----------------------------------------------------------------------------------------------
# Run directories, policy exports, finished runs
# ----------------------------------------------------------------------------------------------
def test_policy_export_is_small_evaluates_and_cannot_be_resumed(tmp_path, capsys):
    env_fn = fake_env_fn({1: 1.0, 2: 0.0, 3: 0.0})
    out = train(tiny_args(tmp_path, num_envs=8, minibatch_size=32, total_timesteps=2 * 8 * 8), env_fn=env_fn)
    policy = out["run_dir"] / "policy_stage1.pt"
    assert policy.exists() and policy.stat().st_size < (out["run_dir"] / "best.pt").stat().st_size
    saved = torch.load(policy, weights_only=False)
    assert saved["policy_only"] and "optimizer" not in saved and "ranks" not in saved
    args = ppo_cli.parse_args(["--eval", str(policy), "--episodes", "6", "--eval-stages", "1"])
    assert ppo_eval.evaluate(args, env_fn=env_fn)[1][:3] == (6, 6, 3.0)
    with pytest.raises(ValueError, match="policy-only"):
        ppo_cli.parse_args(["--resume", str(policy)])
    exported = ppo_cli.export_policy(str(out["run_dir"] / "final.pt"), str(tmp_path / "final_policy.pt"))
    with pytest.raises(ValueError, match="final_policy.pt: exists; give a new file name"):
        ppo_cli.export_policy(str(out["run_dir"] / "final.pt"), str(exported))
    saved = torch.load(exported, weights_only=False)
    assert saved["policy_only"] and saved["curriculum"]["stage"] == 2 and saved["global_step"] == 2 * 8 * 8
    assert all(torch.equal(v, out["agent"].state_dict()[k]) for k, v in saved["agent"].items())


def test_init_from_starts_a_new_run_from_a_policys_weights_at_its_stage(tmp_path):
    env_fn = fake_env_fn({1: 1.0, 2: 0.0, 3: 0.0})
    out = train(tiny_args(tmp_path, num_envs=8, minibatch_size=32, total_timesteps=2 * 8 * 8), env_fn=env_fn)
    policy = ppo_cli.export_policy(str(out["run_dir"] / "final.pt"), str(tmp_path / "stage2.pt"))
    argv = ["--init-from", str(policy), "--run-name", "fine", "--total-timesteps", str(8 * 8), "--ent-coef", "0.01",
            "--learning-rate", "1e-4", "--num-envs", "8"]
    args = ppo_cli.parse_args(argv)
    # the export's settings are the defaults; the run is new (own name, length), at the export's stage
    assert (args.start_stage, args.run_name, args.total_timesteps, args.ent_coef) == (2, "fine", 64, 0.01)
    assert (args.hidden, args.seed, args.horizon, args.runs_dir) == ((32, 32), 3, 8, str(tmp_path / "runs"))
    run = ppo_stack.make_run(args, env_fn, 0, 1, 0)
    saved = torch.load(policy, weights_only=False)["agent"]
    assert all(torch.equal(v, run.agent.state_dict()[k]) for k, v in saved.items())  # weights and normalisers
    assert run.optimizer.state_dict()["state"] == {} and run.optimizer.param_groups[0]["lr"] == 1e-4
    assert not torch.equal(saved["actor_logstd"], torch.full_like(saved["actor_logstd"], -1.5))
    noisy = ppo_stack.make_run(ppo_cli.parse_args(argv + ["--init-logstd", "-1.5", "--run-name", "noisy"]), env_fn,
                               0, 1, 0)  # a new start noise replaces the learned one; every other weight is the policy's
    assert torch.equal(noisy.agent.actor_logstd.detach(), torch.full_like(saved["actor_logstd"], -1.5))
    assert all(torch.equal(v, noisy.agent.state_dict()[k]) for k, v in saved.items() if k != "actor_logstd")
    assert (run.global_step, run.update, run.curriculum.stage, len(run.curriculum.successes)) == (0, 0, 2, 0)
    fine = train(args, env_fn=env_fn)
    assert [(r["global_step"], r["stage"]) for r in fine["history"]] == [(64, 2)]
    assert not torch.equal(flat_state(fine["agent"]), flat_state(out["agent"]))  # it trained on
    more = ppo_cli.parse_args(["--resume", str(fine["run_dir"] / "last.pt"), "--total-timesteps", str(2 * 8 * 8)])
    assert more.init_from is None and more.start_stage == 2
    # another curriculum from the same policy: the policy's stage is no start stage there (none was given)
    assert ppo_cli.parse_args(argv + ["--curriculum", "absolute"]).start_stage is None
    assert ppo_cli.parse_args(argv + ["--curriculum", "fixed"]).start_stage == 2
    for given in (["--start-stage", "2"], ["--start_stage", "2"], ["--start-stage=2"]):
        with pytest.raises(ValueError, match="--start-stage 2 with --curriculum absolute"):
            ppo_cli.parse_args(argv + ["--curriculum", "absolute", *given])
    train(more, env_fn=env_fn)
    from ppo_plot import setting_changes
    assert setting_changes(str(fine["run_dir"])) == []  # where the run began is not a change of its settings
    for extra, message in ((["--hidden", "16"], "--init-from .* keeps .*--hidden"),
                           (["--num-objects", "2"], "network for --num-objects 3"),
                           (["--observe-current", "state"], "network for --observe-current index"),
                           (["--resume", str(out["run_dir"] / "last.pt")], "--resume and --init-from exclude"),
                           (["--preset", "paper"], "--preset cannot be combined with --init-from")):
        with pytest.raises(ValueError, match=message):
            ppo_cli.parse_args(argv + extra)
    with pytest.raises(ValueError, match="--eval and --init-from exclude each other"):
        ppo_stack.validate(dataclasses.replace(args, eval=str(policy)))
    older = torch.load(policy, weights_only=False)
    del older["args"]["stage_window"]  # an export from before the field: the new run gets the preset's window
    torch.save(older, tmp_path / "older.pt")
    assert ppo_cli.parse_args(["--init-from", str(tmp_path / "older.pt")]).stage_window == 2048
    assert ppo_cli.parse_args(["--eval", str(tmp_path / "older.pt")]).stage_window is None  # as it trained
    with pytest.raises(ValueError, match="--init-from .*does not exist"):
        ppo_cli.parse_args(["--init-from", str(tmp_path / "none.pt")])


def test_stage_window_sets_how_many_episodes_decide_an_advance_and_may_change_on_resume(tmp_path):
    env_fn = fake_env_fn({1: 1.0, 2: 0.0, 3: 0.0})
    assert ppo_stack.make_run(tiny_args(tmp_path), env_fn, 0, 1, 0).curriculum.successes.maxlen == 4  # num_envs
    assert ppo_stack.Args().stage_window == 2048 and ppo_stack.PRESETS["paper"].stage_window is None  # the release's
    # 8 envs finish 16, 24, 8, ... stage-1 successes in their updates (episodes of 3 steps, rollouts of 8 steps)
    for window, advanced in ((16, [2, 2, 2]), (17, [1, 2, 2]), (41, [1, 1, 2])):
        out = train(tiny_args(tmp_path, run_name=f"w{window}", num_envs=8, minibatch_size=32, stage_window=window,
                              total_timesteps=3 * 8 * 8), env_fn=env_fn)
        assert [r["next_stage"] for r in out["history"]] == advanced
    half = train(tiny_args(tmp_path, run_name="half", num_envs=8, minibatch_size=32, stage_window=10 ** 6,
                           total_timesteps=8 * 8), env_fn=env_fn)
    assert half["curriculum"].stage == 1  # the window never fills
    args = ppo_cli.parse_args(["--resume", str(half["run_dir"] / "last.pt"), "--stage-window", "8",
                                 "--total-timesteps", str(2 * 8 * 8)])
    run = ppo_stack.make_run(args, env_fn, 0, 1, 0)
    assert run.curriculum.successes.maxlen == 8 and run.curriculum.full  # the last 8 recorded episodes
    assert train(args, env_fn=env_fn)["curriculum"].stage == 2
    with pytest.raises(ValueError, match="--stage-window 0: must be >= 1"):
        ppo_stack.validate(tiny_args(tmp_path, stage_window=0))


def test_a_run_directory_holds_one_run(tmp_path):
    args = tiny_args(tmp_path, total_timesteps=8 * 8)
    train(args, env_fn=fake_env_fn())
    with pytest.raises(ValueError, match="already holds a run.*--resume"):
        train(args, env_fn=fake_env_fn())
    auto = [ppo_stack.ppo_io.run_dir_for(dataclasses.replace(args, run_name=None)) for _ in range(2)]
    assert auto[0] != auto[1] and auto[0].parent == Path(args.runs_dir) and str(os.getpid()) in auto[0].name
    two = [train(dataclasses.replace(args, run_name=None), env_fn=fake_env_fn())["run_dir"] for _ in range(2)]
    assert two[0] != two[1] and all((d / "final.pt").exists() for d in two)  # started in the same second


def test_a_file_as_runs_dir_is_refused_before_work(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ValueError, match="--runs-dir .*afile.*is not a writable directory"):
        train(tiny_args(tmp_path, runs_dir=str(tmp_path / "afile" / "runs")), env_fn=fake_env_fn())


def test_resuming_a_finished_run_changes_nothing(tmp_path, capsys):
    out = train(tiny_args(tmp_path, total_timesteps=2 * 8 * 8), env_fn=fake_env_fn())
    last = out["run_dir"] / "last.pt"
    before = last.stat().st_mtime_ns
    args = ppo_cli.parse_args(["--resume", str(last)])
    again = train(args, env_fn=fake_env_fn())
    assert again["history"] == [] and last.stat().st_mtime_ns == before
    assert "nothing to do" in capsys.readouterr().out


def test_paper_preset_keeps_the_release_values():
    paper, cpu = ppo_stack.PRESETS["paper"], Args()
    # the release's (docs/reference.md: PPO, reward lambdas): discount 0.99, the paper's lambdas
    assert (paper.gamma, paper.grasp_scale, paper.touching_table_scale, paper.grip_scale, paper.box_to_goal_scale,
            paper.action_penalty_scale, paper.reward_scales, paper.ent_coef, paper.kl_threshold, paper.update_epochs
            ) == (0.99, None, None, None, None, None, {}, 0.0, 0.008, 8)
    differs = {f.name for f in dataclasses.fields(Args) if getattr(paper, f.name) != getattr(cpu, f.name)}
    assert differs == {"preset", "num_envs", "minibatch_size", "backend", "total_timesteps", *ppo_stack.RELEASE_VALUES}


def test_reward_lambdas_reach_the_environment():
    env = ppo_stack.make_env(Args(touching_table_scale=2.5, reward_scales={"ee_to_box": 10.0}), num_envs=1, seed=0,
                             device="cpu", nthread=1)
    assert env.reward_scales["touching_table"] == 2.5 and env.reward_scales["ee_to_box"] == 10.0
    assert env.reward_scales["grasp"] == Args().grasp_scale == 5.0
    assert env.reward_scales["grip"] == Args().grip_scale == 5.0  # the CPU preset's addition
    assert Args().action_penalty_scale is None and env.reward_scales["action_penalty"] == 0.01  # the paper's
    env = ppo_stack.make_env(Args(action_penalty_scale=0.1), num_envs=1, seed=0, device="cpu", nthread=1)
    assert env.reward_scales["action_penalty"] == 0.1
    assert Args().box_to_goal_scale is None and env.reward_scales["box_to_goal"] == 5.0  # the paper's
    env = ppo_stack.make_env(Args(box_to_goal_scale=25.0), num_envs=1, seed=0, device="cpu", nthread=1)
    assert env.reward_scales["box_to_goal"] == 25.0
    paper = ppo_stack.make_env(dataclasses.replace(ppo_stack.PRESETS["paper"], backend="cpu"), num_envs=1, seed=0,
                               device="cpu", nthread=1)
    assert paper.reward_scales == stack_env.REWARD_SCALES  # the paper's lambdas, grasp 0 for cubes, no grip


def test_the_papers_text_variants_reach_the_environment_from_the_command_line():
    """Each reading of the paper's text that differs from the release is a flag, and the environment gets it."""
    argv = ["--distance", "l2sq", "--start-noise", "paper", "--joint-penalty", "initial", "--no-air-goal-single",
            "--table-threshold", "paper", "--orientation-ref", "initial", "--heights", "resting",
            "--current-object", "first_pending"]
    fields = ("distance", "start_noise", "joint_penalty", "air_goal_single", "table_threshold", "orientation_ref",
              "heights", "current_object")
    env = ppo_stack.make_env(ppo_cli.parse_args(argv), num_envs=1, seed=0, device="cpu", nthread=1)
    assert tuple(getattr(env, f) for f in fields) == ("l2sq", "paper", "initial", False, "paper", "initial",
                                                      "resting", "first_pending")
    release = ppo_stack.make_env(Args(), num_envs=1, seed=0, device="cpu", nthread=1)
    assert tuple(getattr(release, f) for f in fields) == ("l1", "release", "midrange", True, "release", "down",
                                                          "release", "release")


def test_default_minibatches_in_a_training_run(tmp_path):
    out = train(tiny_args(tmp_path, minibatch_size=None, num_minibatches=4), env_fn=fake_env_fn())
    assert {r["num_minibatches"] for r in out["history"]} == {4}


@pytest.mark.parametrize("fields, message", [
    (dict(eval_stages=(1,)), "--eval-stages 1: needs --eval"),
    (dict(eval=__file__, eval_stages=(4,)), "--eval-stages 4: needs --eval PATH and numbers of active objects"),
    (dict(eval=__file__, video="clip.avi"), "--video clip.avi: must end in .mp4 or .gif"),
    (dict(eval=__file__, video="/no/such/dir/clip.mp4"), "in a folder that exists"),
    (dict(review_stages=-0.1), "--review-stages -0.1: must be a fraction"),
    (dict(review_stages=0.5, curriculum="absolute"), "--review-stages 0.5 with --curriculum absolute"),
    (dict(reward_scales={"let_go": 2.0}, curriculum="absolute"), "--reward-scales let_go 2.0 with --curriculum abs"),
    (dict(reward_scales={"disturb": 2.0}, curriculum="absolute"), "--reward-scales disturb 2.0 with --curriculum ab"),
    (dict(reward_scales={"arrive": 2.0}, curriculum="absolute"), "--reward-scales arrive 2.0 with --curriculum abs"),
    (dict(open_snapshot_hand=0.5), "--open-snapshot-hand 0.5 needs --start-snapshots"),
    (dict(start_snapshots_of="failed"), "--start-snapshots-of failed needs --start-snapshots F > 0"),
    (dict(start_snapshots_at="placed"), "--start-snapshots-at placed needs --start-snapshots F > 0"),
    (dict(start_near_goal=1.0), "--start-near-goal 1.0: must be a fraction >= 0 and < 1"),
    (dict(let_go_held=True), "--let-go-held needs --sub-goal-speed V or --sub-goal-clear H"),
    (dict(hold_last_sub_goal=True), "--hold-last-sub-goal needs --sub-goal-speed V or --sub-goal-clear H"),
    (dict(sub_goal_clear=0.6), r"--sub-goal-clear 0.6: must be a height > 0 and <= 0.5 \(m\)"),
    (dict(sub_goal_clear=0.09, curriculum="absolute"), "--sub-goal-clear 0.09 with --curriculum absolute"),
    (dict(sub_goal_speed=-1.0), r"--sub-goal-speed -1.0: must be a speed > 0 \(m/s\)"),
    (dict(open_snapshot_hand=1.5, start_snapshots=0.5), "--open-snapshot-hand 1.5: must be a fraction from 0 to 1"),
    (dict(observe_slot_rise_max=0.065), "--observe-slot-rise-max 0.065 needs --observe-current state"),
    (dict(observe_slot_rise_max=0.0, observe_current="state"), "--observe-slot-rise-max 0.0: must be a height > 0"),
])
def test_eval_and_curriculum_flags_are_checked_before_work(fields, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        ppo_stack.validate(dataclasses.replace(Args(), **fields))


def test_foreign_and_truncated_checkpoints_get_one_line(tmp_path):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not a checkpoint of ppo_stack.py"):
        ppo_cli.parse_args(["--eval", str(tmp_path / "foreign.pt")])
    out = train(tiny_args(tmp_path, total_timesteps=8 * 8), env_fn=fake_env_fn())
    data = (out["run_dir"] / "last.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="--resume .*cut.pt: not a readable checkpoint"):
        ppo_cli.parse_args(["--resume", str(tmp_path / "cut.pt")])


def test_minibatch_follows_the_rollout_unless_set():
    assert ppo_stack.minibatch_for(Args(), 150) == 3200  # 256 x 150 / 12, the CPU preset
    assert ppo_stack.minibatch_for(Args(num_envs=16), 150) == 200  # a small run just works
    assert ppo_stack.minibatch_for(Args(num_envs=16, minibatch_size=64), 150) == 64
    ppo_stack.validate(Args(num_envs=16))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message a machine without a GPU gives")
@pytest.mark.parametrize("argv", [["--preset", "paper"], ["--backend", "warp", "--device", "cuda"]])
def test_gpu_settings_on_a_cpu_machine_get_one_line(argv, tmp_path):
    with pytest.raises(SystemExit, match="no CUDA GPU is visible to torch"):
        ppo_stack.main(argv + ["--runs-dir", str(tmp_path)])
    assert not any(tmp_path.iterdir())  # nothing written


def test_resume_and_eval_accept_only_the_flags_that_may_change(tmp_path):
    out = train(tiny_args(tmp_path, total_timesteps=8 * 8), env_fn=fake_env_fn())
    last = str(out["run_dir"] / "last.pt")
    for argv, message in ((["--resume", last, "--clip-coef", "0.1"], "--clip-coef 0.1: --resume"),
                          (["--resume", last, "--curriculum", "absolute"], "was run with --curriculum permute"),
                          (["--resume", last, "--num-envs", "8"], "was run with --num-envs 4"),
                          (["--eval", last, "--num-objects", "2"], "--num-objects 2: --eval"),
                          (["--eval", last, "--hidden", "64", "64"], "was run with --hidden (32, 32)")):
        with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
            ppo_cli.parse_args(argv)
    longer = ppo_cli.parse_args(["--resume", last, "--total-timesteps", "1000"])
    assert longer.total_timesteps == 1000 and longer.learning_rate == Args().learning_rate
    reweighted = ppo_cli.parse_args(["--resume", last, "--box-to-goal-scale", "25"])  # a lambda may change
    assert reweighted.box_to_goal_scale == 25.0 and ppo_stack.reward_overrides(reweighted)["box_to_goal"] == 25.0
    assert dataclasses.replace(reweighted, box_to_goal_scale=None) == ppo_cli.parse_args(["--resume", last])
    success_worth = ppo_cli.parse_args(["--resume", last, "--goal-achieved-scale", "1000"])
    assert ppo_stack.reward_overrides(success_worth)["goal_achieved"] == 1000.0
    assert "goal_achieved" not in ppo_stack.reward_overrides(ppo_cli.parse_args(["--resume", last]))  # the paper's 150
    assert ppo_cli.parse_args(["--resume", last, "--gamma", "0.99"]).gamma == 0.99  # the discount may change too
    bonus = ppo_cli.parse_args(["--resume", last, "--ent-coef", "0.02"])  # and the entropy coefficient
    assert bonus.ent_coef == 0.02 and ppo_stack.ppo_config(bonus, bonus.horizon, 1).ent_coef == 0.02
    cut = ppo_cli.parse_args(["--resume", last, "--minibatch-size", "32", "--update-epochs", "3"])  # and the cuts
    assert (ppo_stack.ppo_config(cut, cut.horizon, 1).minibatch_size, cut.update_epochs) == (32, 3)
    with pytest.raises(ValueError, match="--gamma 1.5: must be finite and in"):
        ppo_cli.parse_args(["--resume", last, "--gamma", "1.5"])
    assert ppo_cli.parse_args(["--eval", last, "--episodes", "3", "--seed", "9"]).hidden == (32, 32)


# ----------------------------------------------------------------------------------------------
# The committed policy (README, "Learning on a CPU"): it loads and still behaves with the current code
# ----------------------------------------------------------------------------------------------
COMMITTED_POLICY = REPO / "checkpoints" / "stage1_seed1.pt"


@pytest.mark.parametrize("name", ["stage1_seed1.pt", "stage1_seed3.pt", "stage1_release-net_seed1.pt"])
def test_committed_policy_loads_evaluates_and_still_reaches(name, capsys):
    """The committed policies (README, Checkpoints) load with the settings they trained with and still succeed with the
    current code: 0.89-0.91 of 1,000 episodes (README), so at least 6 of 8 here."""
    policy = COMMITTED_POLICY.parent / name
    assert policy.stat().st_size < 2_000_000  # a policy-only export
    args = ppo_cli.parse_args(["--eval", str(policy), "--episodes", "8", "--eval-stages", "1",
                                 "--seed", "3", "--torch-threads", "1", "--env-threads", "1", "--no-compile-env"])
    # each keeps the settings it trained with: the release's heights and current-object rule, the grip term
    assert (args.heights, args.current_object, args.grip_scale) == ("release", "release", 5.0)
    release_net = "release-net" in name  # the chain's policy: the 256-wide trunk, box-to-goal 50, action penalty 0.1
    assert ppo_stack.default_hidden(args) == ((256, 256, 256) if release_net else (256, 128, 64)), args.hidden
    assert (args.box_to_goal_scale, args.action_penalty_scale) == ((50.0, 0.1) if release_net else (None, None))
    assert args.clip_observations == (None if release_net else 5.0) and args.reward_scales == {}
    if not release_net:  # the CPU preset's settings from scratch, as they are today
        preset = ppo_stack.Args()
        trained = (args.kl_threshold, args.ent_coef, args.goal_achieved_scale, args.update_epochs, args.gamma)
        assert trained == (preset.kl_threshold, preset.ent_coef, preset.goal_achieved_scale, preset.update_epochs,
                           preset.gamma), trained
    successes, episodes, length, ee_dist, _ = ppo_eval.evaluate(args)[1]
    assert episodes == 8 and 1 <= length <= 150 and args.lr_schedule == "adaptive"
    assert successes >= 6, successes
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("success_rate: ")


def test_the_committed_observe_current_policy_reads_its_wider_observation_and_reaches():
    """The stage-1 policy trained with --observe-current state (README, Checkpoints) builds the 83-value observation it
    trained on and succeeds: 0.50-0.61 of 500 deterministic episodes at seeds 7 and 8 (docs/cpu_learning.md), so at
    least 4 of 16 here."""
    args = ppo_cli.parse_args(["--eval", str(COMMITTED_POLICY.parent / "stage1_observe-current_seed1.pt"),
                               "--episodes", "16", "--eval-stages", "1", "--seed", "3", "--torch-threads", "1",
                               "--env-threads", "1", "--no-compile-env"])
    assert args.observe_current == "state" and ppo_stack.make_env(args, 1, 0, "cpu", 1).obs_dim == 64 + 19
    successes, episodes, _, _, _ = ppo_eval.evaluate(args)[1]
    assert episodes == 16 and successes >= 4, successes


def test_a_policy_from_before_a_setting_existed_keeps_the_behaviour_it_trained_with(tmp_path):
    """A policy export whose settings lack the fields added later (the goal heights, the current-object rule, the raw
    observation clip, the critic's trunk, the switch, the start states, the release's values for the CPU preset's
    departures) is read with the behaviour it trained with (ppo_cli.LEGACY_VALUES and RELEASE_VALUES), and a lambda set
    through --reward-scales before it had a flag is read into the flag's field."""
    ckpt = torch.load(COMMITTED_POLICY, weights_only=False)
    new_fields = ("heights", "current_object", "clip_observations", "separate_critic", "switch_at", "switch",
                  "start_snapshots", "start_placed", "gamma", "grasp_scale", "grip_scale", "action_penalty_scale")
    ckpt["args"] = {k: v for k, v in ckpt["args"].items() if k not in new_fields}
    ckpt["args"]["reward_scales"] = {"grip": 5.0, "action_penalty": 0.1}
    old = tmp_path / "old_policy.pt"
    torch.save(ckpt, old)
    args = ppo_cli.parse_args(["--eval", str(old), "--episodes", "2", "--eval-stages", "1"])
    assert (args.heights, args.current_object, args.clip_observations) == ("resting", "first_pending", None)
    assert (args.separate_critic, args.switch_at, args.switch, args.start_snapshots, args.start_placed) == \
        (False, None, {}, 0.0, 0.0)
    assert (args.gamma, args.grasp_scale) == (0.99, None)  # the release's, as the CPU preset's departures are newer
    assert (args.grip_scale, args.action_penalty_scale, args.reward_scales) == (5.0, 0.1, {})


def test_eval_from_the_command_line_runs_the_tool_beside_the_trainer(tmp_path):
    """python ppo_stack.py --eval: the trainer parses the flags and ppo_eval.py evaluates, sharing one
    copy of the trainer's module (the one run as __main__)."""
    policy = str(COMMITTED_POLICY)
    r = subprocess.run([sys.executable, str(REPO / "ppo_stack.py"), "--eval", policy, "--episodes", "2",
                        "--eval-stages", "1", "--torch-threads", "1", "--env-threads", "1"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith(f"[eval] {policy}: 2 episodes per stage") and len(lines) == 4, r.stdout
    assert lines[-1].startswith("success_rate: ") and lines[-1].split()[2].endswith("/2)"), lines[-1]
    assert not any(tmp_path.iterdir())  # nothing written


def test_failure_kinds_sort_the_failed_episodes():
    """tools/success_by_height.py: lifted beats pushed, which needs a shift over 5 cm; successes are not counted;
    leaving the table is counted on top of the kind."""
    import success_by_height as tool
    from stack_env import TABLE_TOP
    success = torch.tensor([1.0, 0, 0, 0, 0, 0])
    lift = torch.tensor([0.10, 0.05, 0.05, 0.03, 0.01, 0.0])
    shift = torch.tensor([0.30, 0.00, 0.20, 0.20, 0.04, 0.06])
    low = torch.full((6,), TABLE_TOP + 0.03)
    low[3] = TABLE_TOP - 0.1  # pushed off the table
    assert tool.failure_kinds(success, lift, shift, low) == {"failed": 5, "lifted": 2, "pushed": 2, "untouched": 1,
                                                             "off_table": 1}


def test_follow_keeps_each_episodes_extremes_until_it_ends():
    """tools/success_by_height.py's Follow, on states set by hand: the current object raised 10 cm in env 0 and
    moved 10 cm sideways in env 1, whose episode has already ended (so it keeps what it had)."""
    import success_by_height as tool
    from stack_env import StackEnv
    env = StackEnv(2, 3, seed=0, nthread=1)
    env.reset(seed=0)
    follow = tool.Follow()
    follow(env, torch.tensor([False, False]))
    lift0, low0 = follow.lift.clone(), follow.low.clone()
    assert torch.all(follow.shift == 0) and torch.all(lift0.abs() < 0.02)  # resting (spawned 1.3 cm up)
    adr = env._obj_q_adr[env.order[:, 0]]  # [env, 7] qpos addresses of each env's current object
    qpos = env.physics.qpos.clone()
    qpos[0, adr[0, 2]] += 0.10
    qpos[1, adr[1, 0]] += 0.10
    env.physics.reset(torch.arange(2), qpos, torch.zeros(2, env.model.nv), env.targets)
    follow(env, torch.tensor([False, True]))
    assert follow.lift[0] == pytest.approx(float(lift0[0]) + 0.10, abs=1e-4)
    assert follow.shift[0] == pytest.approx(0.0, abs=1e-4) and follow.low[0] == pytest.approx(float(low0[0]), abs=1e-6)
    assert follow.shift[1] == 0 and follow.lift[1] == lift0[1]  # ended: not followed any more
    qpos[0, adr[0, 2]] -= 0.10
    env.physics.reset(torch.arange(2), qpos, torch.zeros(2, env.model.nv), env.targets)
    follow(env, torch.tensor([False, True]))
    assert follow.lift[0] == pytest.approx(float(lift0[0]) + 0.10, abs=1e-4)  # the highest, not the last


def test_success_by_height_splits_the_eval_episodes(capsys):
    """tools/success_by_height.py: bands partition the episodes (hand-made values), and on the committed policy
    the total is what --eval reports for the same seed."""
    import success_by_height as tool  # tools/ is on the path (conftest.py)
    rows = tool.by_band(torch.tensor([0.02, 0.05, 0.07, 0.15, 0.3]), torch.tensor([1.0, 0, 1, 0, 0]),
                          torch.tensor([0.0, 0.01, 0.0, 0.03, 0.05]), (0.06, 0.12, 0.20))
    assert [(r["episodes"], r["successes"]) for r in rows] == [(2, 1), (1, 1), (1, 0), (1, 0)]
    assert rows[0]["failed_lift"] == pytest.approx(0.01) and math.isnan(rows[1]["failed_lift"])
    assert rows[3]["failed_lift"] == pytest.approx(0.05)
    policy = str(COMMITTED_POLICY)
    out = tool.main(tool.Split(policy, episodes=8, seed=3))
    split, carry, kinds = out["bands"], out["carry"], out["kinds"]
    args = ppo_cli.parse_args(["--eval", policy, "--episodes", "8", "--eval-stages", "1", "--seed", "3"])
    assert sum(r["episodes"] for r in split) == sum(r["episodes"] for r in carry) == 8
    successes = ppo_eval.evaluate(args)[1][0]
    assert sum(r["successes"] for r in split) == sum(r["successes"] for r in carry) == successes
    assert kinds["failed"] == 8 - successes == kinds["lifted"] + kinds["pushed"] + kinds["untouched"]
    with pytest.raises(ValueError, match="rising bands"):
        tool.main(tool.Split(policy, bands=(0.1, 0.05)))
    with pytest.raises(ValueError, match="--carry-bands"):
        tool.main(tool.Split(policy, carry_bands=(0.2, 0.2)))


def test_stage2_probe_release_opens_the_fingers_and_the_rise_lifts_the_hand(capsys):
    """tools/stage2_probe.py on the best committed policy at stage 2: a forced release opens the fingers wider than
    the policy's own actions do, and a rising release takes the hand higher, in the steps after the first placement."""
    import stage2_probe as tool  # tools/ is on the path (conftest.py)
    policy = str(COMMITTED_POLICY.parent / "stage1_release-net_seed1.pt")
    own = tool.main(tool.Probe(policy, episodes=24, seed=7, release_steps=(0, 8)))
    risen = tool.main(tool.Probe(policy, episodes=24, seed=7, release_steps=(10,), rise=0.1))[10]
    assert own[0]["placed_first"].sum() >= 12, "test set-up: the policy should place its first cube in most episodes"
    assert torch.equal(own[0]["placed_first"], own[8]["placed_first"])  # the release starts after the placement
    gap = {k: float(own[k]["trace"][5][:, 2].mean()) for k in (0, 8)}
    assert gap[8] > gap[0] + 0.005, gap
    height = float(risen["trace"][10][:, 3].mean()), float(own[0]["trace"][10][:, 3].mean())
    assert height[0] > height[1] + 0.01, height
    with pytest.raises(ValueError, match="--rise"):
        tool.main(tool.Probe(policy, rise=-0.1))


def test_the_paper_cpu_preset_is_the_release_at_cpu_scale():
    """--preset paper-cpu: every value the CPU preset departs from is the release's again (the paper preset's), and
    the scale (environments, minibatches, backend) stays the CPU preset's."""
    cpu, paper, both = (ppo_cli.parse_args(["--preset", name]) for name in ("cpu", "paper", "paper-cpu"))
    for field in ppo_stack.RELEASE_VALUES:
        assert getattr(both, field) == getattr(paper, field) != getattr(cpu, field), field
    assert (both.num_envs, both.minibatch_size, both.backend) == (cpu.num_envs, cpu.minibatch_size, "cpu")
    differ = {f.name for f in dataclasses.fields(Args) if getattr(both, f.name) != getattr(cpu, f.name)}
    assert differ == set(ppo_stack.RELEASE_VALUES) | {"preset"}, differ


def test_eval_runs_in_batches_of_num_envs_and_the_multiplier_keeps_its_old_name_s_value(capsys):
    """--eval --num-envs 3 --episodes 7: three batches (the last cut to one episode), 7 episodes counted; without
    --num-envs one environment per episode. A checkpoint saved with the 0.01 multiplier under its old name
    (reward_scale) reads it as --reward-multiplier."""
    assert "reward_scale" in torch.load(COMMITTED_POLICY, weights_only=False)["args"]
    base = ["--eval", str(COMMITTED_POLICY), "--episodes", "7", "--eval-stages", "1", "--torch-threads", "1"]
    assert ppo_cli.parse_args(base).num_envs == 7 and ppo_cli.parse_args(base).reward_multiplier == 0.01
    args = ppo_cli.parse_args(base + ["--num-envs", "3"])
    built = []

    def env_fn(a, **kw):
        built.append(kw["num_envs"])
        return ppo_stack.make_env(a, **kw)

    successes, episodes, length, _, _ = ppo_eval.evaluate(args, env_fn=env_fn)[1]
    assert built == [3] and episodes == 7 and 0 <= successes <= 7 and 1 <= length <= 150
    assert "(" + f"{successes:>3}/7" in capsys.readouterr().out


CHAIN = COMMITTED_POLICY.parent / "stage2_tower_seed1_last.pt"


def resume_one_update(checkpoint: Path, tmp_path: Path) -> tuple[dict, int, dict]:
    """--resume a committed full checkpoint, copied into a folder of its run's name, for one more update: the run's
    output, the checkpoint's step and the last.pt written after it."""
    ckpt = torch.load(checkpoint, weights_only=False)
    folder = tmp_path / ckpt["args"]["run_name"]
    folder.mkdir()
    shutil.copy(checkpoint, folder / "last.pt")
    out = train(ppo_cli.parse_args(["--resume", str(folder / "last.pt"), "--total-timesteps",
                                    str(ckpt["global_step"] + 1), "--no-compile-env", "--torch-threads", "1",
                                    "--env-threads", "1"]))
    return out, ckpt["global_step"], torch.load(folder / "last.pt", weights_only=False)


def test_reward_scales_given_after_a_checkpoint_that_set_some_replace_only_the_terms_named():
    """A checkpoint trained with --reward-scales: --init-from it with --reward-scales TERM VALUE (the form used
    without a checkpoint) changes the named term and keeps the others; --resume refuses the change, naming it."""
    saved = torch.load(CHAIN, weights_only=False)["args"]["reward_scales"]
    args = ppo_cli.parse_args(["--init-from", str(CHAIN), "--reward-scales", "let_go", "2"])
    assert args.reward_scales == {**saved, "let_go": 2.0} and saved["let_go"] == 5.0
    assert ppo_cli.parse_args(["--init-from", str(CHAIN)]).reward_scales == saved
    with pytest.raises(ValueError, match="--reward-scales .*let_go.*--resume"):
        ppo_cli.parse_args(["--resume", str(CHAIN), "--reward-scales", "let_go", "2"])


def test_the_committed_stage2_run_builds_towers_and_resumes_where_it_stopped(tmp_path, capsys):
    """The stage-2 run (README, Checkpoints) is a full checkpoint: --eval reads it and builds the 2-cube tower (450 and 452
    of 500 at seeds 7 and 8, so at least 10 of 16 here; its stage 1, kept trained by --review-stages, 497 and 497, so
    at least 6 of 8), and --resume from a copy in a folder of its run's name continues it from its step with its
    settings (the sub-goal rules, let_go, review stages, start snapshots)."""
    base = ["--eval", str(CHAIN), "--seed", "3", "--torch-threads", "1", "--env-threads", "1", "--no-compile-env"]
    args = ppo_cli.parse_args(base + ["--episodes", "8", "--eval-stages", "1"])
    assert (args.review_stages, args.reward_scales["let_go"], args.start_snapshots, args.observe_current) == (
        0.25, 5.0, 0.5, "state")
    assert (args.sub_goal_clear, args.sub_goal_speed, args.dense_terms) == (0.09, 0.05, "progress")
    successes, episodes, _, _, _ = ppo_eval.evaluate(args)[1]
    assert episodes == 8 and successes >= 6, successes
    args = ppo_cli.parse_args(base + ["--episodes", "16", "--eval-stages", "2", "--num-envs", "16"])
    successes, episodes, _, _, _ = ppo_eval.evaluate(args)[2]
    assert episodes == 16 and successes >= 10, successes
    out, step, after = resume_one_update(CHAIN, tmp_path)
    assert after["global_step"] == step + 256 * 150 and after["curriculum"]["stage"] == 2
    assert out["history"][0]["stage"] == 2


STANDING = COMMITTED_POLICY.parent / "stage2_standing_seed1_last.pt"


def test_the_committed_standing_run_keeps_its_settings_and_stage_1_and_resumes(tmp_path):
    """The standing-tower run (README, Checkpoints; a full checkpoint, the join point of that chain): it loads with
    the settings it trained with (training's stricter rule, the released rule "above", the placed and let-go objects
    paid as progress), still succeeds at stage 1 (496 of 500 at seed 7, so at least 6 of 8 here), and --resume from
    a copy in a folder of its run's name continues it from its step at stage 2."""
    base = ["--eval", str(STANDING), "--seed", "3", "--torch-threads", "1", "--env-threads", "1", "--no-compile-env"]
    args = ppo_cli.parse_args(base + ["--episodes", "8", "--eval-stages", "1"])
    assert (args.hold_last_sub_goal, args.released_rule, args.goal_achieved_scale) == (True, "above", 1000.0)
    assert (args.reward_scales["released"], args.reward_scales["objects_on_target"]) == (11.0, 1.0)
    assert args.dense_terms == "progress" and {"objects_on_target", "released"} <= set(args.progress_terms)
    successes, episodes, _, _, _ = ppo_eval.evaluate(args)[1]
    assert episodes == 8 and successes >= 6, successes
    _, step, after = resume_one_update(STANDING, tmp_path)
    assert after["global_step"] == step + 256 * 150 and after["curriculum"]["stage"] == 2
    assert after["args"]["released_rule"] == "above" and after["args"]["hold_last_sub_goal"]
    assert tuple(after["args"]["progress_terms"]) == tuple(args.progress_terms)


STAGE3 = COMMITTED_POLICY.parent / "stage3_tower_seed1_last.pt"


def test_the_committed_stage3_run_reads_the_capped_slot_and_builds_three_cube_towers():
    """The stage-3 run (README, Checkpoints; a full checkpoint, from the standing-tower run): it loads with the settings
    it trained with (the slot height above the tower's base read capped at 0.065 m, the second cube's sub-goal by the
    clear rule, the step that completes the tower by the paper's rule) and builds the 3-cube tower by the paper's rule:
    178 and 169 of 500 at seeds 7 and 8, so at least 5 of 32 here (15 at this seed), where the standing-tower policy it started from
    completes 3 of 200 (docs/cpu_learning.md, "The last cube by the paper's rule")."""
    base = ["--eval", str(STAGE3), "--seed", "3", "--torch-threads", "1", "--env-threads", "1", "--no-compile-env",
            "--episodes", "32", "--eval-stages", "3", "--num-envs", "32"]
    args = ppo_cli.parse_args(base)
    assert (args.observe_current, args.observe_slot_rise_max, args.hold_last_sub_goal) == ("state", 0.065, False)
    assert (args.sub_goal_clear, args.sub_goal_speed, args.released_rule) == (0.09, 0.05, "above")
    successes, episodes, length, _, _ = ppo_eval.evaluate(args)[3]
    assert episodes == 32 and successes >= 5, successes
    assert 1 <= length <= 150


def test_eval_rule_standing_counts_only_towers_the_paper_s_rule_counts_and_each_set_down():
    """--eval-rule standing (training's --hold-last-sub-goal rule in --eval) against the paper's rule on the same
    starts (deterministic, stage 2): every standing success is a paper's success too (the tower was complete first),
    its episode runs longer (the release and the lift take steps) and its last cube is at rest at the end; the
    standing rule counts fewer; evaluate() prints the same count; a checkpoint without a sub-goal rule is refused."""
    base = ["--eval", str(STANDING), "--seed", "7", "--torch-threads", "1", "--env-threads", "1", "--no-compile-env",
            "--episodes", "16", "--eval-stages", "2"]
    out = {}
    for rule in ("paper", "standing"):
        args = ppo_cli.parse_args(base + ["--eval-rule", rule])
        agent, env, _ = ppo_eval.load_policy(args)
        out[rule] = ppo_eval.run_episodes(agent, env, args, 2, [])
    standing, paper = out["standing"]["success"] > 0, out["paper"]["success"] > 0
    assert standing.sum() >= 2, "test set-up: the policy should let some towers stand"
    assert paper[standing].all() and standing.sum() < paper.sum()
    assert (out["standing"]["length"][standing] > out["paper"]["length"][standing]).all()
    assert (out["standing"]["top_speed"][standing] <= ppo_eval.SET_DOWN).all()
    counted = ppo_eval.evaluate(ppo_cli.parse_args(base + ["--eval-rule", "standing"]))[2]
    assert counted[0] == int(standing.sum()) and counted[4] == counted[0]
    with pytest.raises(ValueError, match="--eval-rule standing: .* trained without a sub-goal rule"):
        ppo_cli.parse_args(["--eval", str(COMMITTED_POLICY), "--eval-rule", "standing"])


def test_stage2_probe_after_tower_releases_from_the_complete_tower_at_rest():
    """tools/stage2_probe.py --after tower on the committed stage-2 run: the release starts on a step at which both
    cubes stand in their slots (within the tolerance box) with the second at rest, at the same step with and without
    it; the rising release lifts the hand; success by the stricter rule needs the tower; a checkpoint without a
    sub-goal rule is refused before work."""
    import stage2_probe as tool  # tools/ is on the path (conftest.py)
    from stack_env import SUCCESS_TOL
    out = tool.main(tool.Probe(str(CHAIN), episodes=16, seed=7, release_steps=(0, 12), rise=0.12, after="tower"))
    began = out[0]["placed_first"]
    assert began.sum() >= 4, "test set-up: the policy should complete its tower in most episodes"
    assert torch.equal(began, out[12]["placed_first"])  # the policy's own steps up to the release's start
    box = SUCCESS_TOL * 3 ** 0.5  # the tolerance box's half-diagonal
    first, second = out[0]["trace"][0][:, 1], out[0]["trace"][0][:, 5]
    assert len(first) == int(began.sum()) and first.max() <= box and second.max() <= box
    held = out[0]["held"]
    assert held[began].isfinite().all() and held[~began].isnan().all()
    assert held[began, 1].min() > -0.01  # the second cube's bottom is not inside the first
    height = float(out[12]["trace"][10][:, 3].mean()), float(out[0]["trace"][10][:, 3].mean())
    assert height[0] > height[1] + 0.01, height
    assert all(int(r["success"].sum()) <= int(began.sum()) for r in out.values())
    with pytest.raises(ValueError, match="--after tower: CHECKPOINT .* use --after first"):
        tool.main(tool.Probe(str(COMMITTED_POLICY), after="tower"))


def test_policy_failures_sorts_every_failed_stage2_episode_and_counts_the_evaluation_s_successes():
    """tools/policy_failures.py on the committed stage-2 run, 16 episodes: its successes are --eval's (the same starts),
    every episode falls in one kind and one distance band; by the paper's rule no step sees the tower complete and the
    episode go on, by training's --hold-last-sub-goal rule some do; a stage without a second object, no episodes and
    the stricter rule for a checkpoint without a sub-goal rule are refused before work."""
    import policy_failures as tool  # tools/ is on the path (conftest.py)
    out = tool.main(tool.Failures(str(CHAIN), episodes=16, seed=3))
    args = ppo_cli.parse_args(["--eval", str(CHAIN), "--seed", "3", "--episodes", "16", "--eval-stages", "2",
                               "--num-envs", "16", "--torch-threads", "1", "--env-threads", "1", "--no-compile-env"])
    successes = ppo_eval.evaluate(args)[2][0]
    assert out["kinds"]["success"] == successes and sum(out["kinds"].values()) == 16
    assert sum(row[2] for row in out["by_distance"]) == 16
    assert successes <= min(out["sub_goal"]) and max(out["in_slot"]) <= 16  # a tower counts both sub-goals
    assert all(counted <= placed for counted, placed in zip(out["sub_goal"], out["in_slot"]))
    assert all(down <= placed for down, placed in zip(out["set_down"], out["in_slot"]))
    assert all(math.isfinite(m) and m >= 0 for m in out["entry_speed_median"])  # every position was reached
    assert out["complete_episodes"] == 0  # the paper's rule ends the episode on the step the tower stands complete
    # the last pick, read from the step the first sub-goal counted: no more episodes than counted it, fewer as they
    # end, and the hand nearer the second cube 20 steps on than on that step (this policy goes for it at once)
    pick = out["next_pick"]
    assert 1 <= pick["counted"] <= out["sub_goal"][0] and pick["episodes"][0] == pick["counted"]
    assert all(a >= b for a, b in zip(pick["episodes"], pick["episodes"][1:]))
    assert all(near <= seen for near, seen in zip(pick["near"], pick["episodes"]))
    at = {after: i for i, after in enumerate(pick["after"])}
    assert pick["hand_xy"][at[20]] < pick["hand_xy"][at[0]] - 0.05 and pick["near"][at[20]] > pick["near"][at[0]]
    # training's stricter rule: the same starts, the tower stands complete while its last cube is held, none succeeds
    # before that cube's sub-goal counts
    held = tool.main(tool.Failures(str(CHAIN), episodes=16, seed=3, hold_last_sub_goal=True))
    assert held["complete_episodes"] >= 1 and max(held["complete_steps"]) >= 2
    assert held["kinds"]["success"] <= held["sub_goal"][1] and sum(held["kinds"].values()) == 16
    for bad, message in (({"stage": 1}, "--stage 1: must be 2 or more"), ({"episodes": 0}, "--episodes 0")):
        with pytest.raises(ValueError, match=message):
            tool.main(tool.Failures(str(CHAIN), **bad))
    with pytest.raises(ValueError, match="--hold-last-sub-goal: CHECKPOINT .* no sub-goal is held back"):
        tool.main(tool.Failures(str(COMMITTED_POLICY), hold_last_sub_goal=True))
    # --start-placed: nearly every episode begins with the first cube in its slot, its sub-goal counted on the first
    # step read; a fraction outside [0, 1) is refused before work
    placed = tool.main(tool.Failures(str(CHAIN), episodes=8, seed=3, start_placed=0.99))
    assert placed["next_pick"]["counted"] >= 7 and placed["next_pick"]["episodes"][0] >= 7
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match=f"--start-placed {bad}: must be >= 0 and < 1"):
            tool.main(tool.Failures(str(CHAIN), start_placed=bad))
    with pytest.raises(ValueError, match="--observe-slot-rise-max 0.065 needs --observe-current state"):
        tool.main(tool.Failures(str(COMMITTED_POLICY), observe_slot_rise_max=0.065))


def test_policy_failures_at_a_longer_episode_length_keeps_every_shorter_success_on_the_same_step():
    """tools/policy_failures.py --episode-length: the same starts and the same deterministic actions, so an episode
    that succeeds within 60 steps succeeds within 150 on the same step; the standing-tower policy (about 100 steps a
    tower) succeeds more often given 150; no episode runs longer than asked; a length below 1 is refused before work."""
    import policy_failures as tool  # tools/ is on the path (conftest.py)
    short, full = (tool.main(tool.Failures(str(STANDING), episodes=8, seed=3, hold_last_sub_goal=True,
                                           episode_length=length)) for length in (60, 150))
    assert max(short["length"]) <= 60 and max(full["length"]) <= 150
    for won, steps, won_full, steps_full in zip(short["success"], short["length"], full["success"], full["length"]):
        assert not won or (won_full and steps == steps_full)
    assert sum(short["success"]) < sum(full["success"])
    with pytest.raises(ValueError, match="--episode-length 0: must be >= 1"):
        tool.main(tool.Failures(str(STANDING), episode_length=0))
