"""Maze toy: the horizon-length study of the paper's section "Horizon length" (Fig. maze-results).

A fixed 10 x 10 maze with four discrete actions and a sparse reward of 1 on reaching the goal.
The horizon length H is both the PPO rollout length and the episode length, as in the paper's
setting ("we gather trajectories for a number of steps equal to the horizon length H").
For every H we train PPO (the project's one PPO, from ppo_stack.py) until the moving-average
success rate reaches 0.9 and record the environment steps that took.

    python maze_toy.py train --horizon 40      # one run, progress line, TensorBoard under runs/
    python maze_toy.py sweep                   # H from below L to well above it, several seeds
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro

# Action index -> (row change, column change). Row 0 is the top row.
ACTIONS = ((-1, 0), (1, 0), (0, -1), (0, 1))  # up, down, left, right
ACTION_NAMES = ("up", "down", "left", "right")


# ----------------------------------------------------------------------------------------------
# The maze
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Maze:
    """A grid of size x size cells with walls between neighbouring cells.

    open_h[r, c]: no wall between (r, c) and (r, c + 1).  open_v[r, c]: no wall between (r, c) and (r + 1, c).
    The outer border is always a wall.
    """

    size: int
    open_h: np.ndarray  # bool [size, size - 1]
    open_v: np.ndarray  # bool [size - 1, size]
    start: tuple[int, int]
    goal: tuple[int, int]

    def cell(self, rc: tuple[int, int]) -> int:
        return rc[0] * self.size + rc[1]

    @property
    def start_cell(self) -> int:
        return self.cell(self.start)

    @property
    def goal_cell(self) -> int:
        return self.cell(self.goal)

    def can_move(self, r: int, c: int, action: int) -> bool:
        dr, dc = ACTIONS[action]
        nr, nc = r + dr, c + dc
        if not (0 <= nr < self.size and 0 <= nc < self.size):
            return False
        if dr:
            return bool(self.open_v[min(r, nr), c])
        return bool(self.open_h[r, min(c, nc)])

    def next_cell_table(self) -> np.ndarray:
        """int64 [size*size, 4]: the cell reached by each action; a wall keeps the agent in place."""
        table = np.empty((self.size * self.size, 4), dtype=np.int64)
        for r in range(self.size):
            for c in range(self.size):
                for a, (dr, dc) in enumerate(ACTIONS):
                    moved = self.can_move(r, c, a)
                    table[r * self.size + c, a] = (r + dr) * self.size + (c + dc) if moved else r * self.size + c
        return table

    def bfs_distances(self, source: int | None = None) -> np.ndarray:
        """Breadth-first-search step counts from `source` (default: the goal) to every cell; -1 if unreachable."""
        table = self.next_cell_table()
        source = self.goal_cell if source is None else source
        dist = np.full(self.size * self.size, -1, dtype=np.int64)
        dist[source] = 0
        queue = deque([source])
        while queue:
            s = queue.popleft()
            for t in table[s]:  # moves are symmetric, so distances *to* the source equal those from it
                if dist[t] < 0:
                    dist[t] = dist[s] + 1
                    queue.append(int(t))
        return dist

    def shortest_path_length(self) -> int:
        """L: the fewest steps from start to goal (raises ValueError if the goal is unreachable)."""
        steps = int(self.bfs_distances()[self.start_cell])
        if steps < 0:
            raise ValueError(f"goal {self.goal} is unreachable from start {self.start}")
        return steps

    def render(self, path: list[int] | None = None) -> str:
        """ASCII picture: S start, G goal, * cells on `path`."""
        on_path = set(path or [])
        lines = ["+" + "---+" * self.size]
        for r in range(self.size):
            row, below = "|", "+"
            for c in range(self.size):
                cell = r * self.size + c
                mark = "S" if (r, c) == self.start else "G" if (r, c) == self.goal else "*" if cell in on_path else " "
                row += f" {mark} " + (" " if c < self.size - 1 and self.open_h[r, c] else "|")
                below += ("   " if r < self.size - 1 and self.open_v[r, c] else "---") + "+"
            lines += [row, below]
        return "\n".join(lines)


def generate_maze(size: int = 10, seed: int = 0, loop_fraction: float = 0.3) -> Maze:
    """Perfect maze by a seeded depth-first backtracker, then `loop_fraction` of the remaining inner
    walls removed at random (loops give several routes, as in an open maze). Start top-left, goal bottom-right."""
    if size < 2:
        raise ValueError(f"maze size must be >= 2, got {size}")
    if not 0.0 <= loop_fraction <= 1.0:
        raise ValueError(f"loop_fraction must be in [0, 1], got {loop_fraction}")
    rng = np.random.default_rng(seed)
    open_h = np.zeros((size, size - 1), dtype=bool)
    open_v = np.zeros((size - 1, size), dtype=bool)
    visited = np.zeros((size, size), dtype=bool)
    visited[0, 0] = True
    stack = [(0, 0)]
    while stack:
        r, c = stack[-1]
        fresh = [(r + dr, c + dc) for dr, dc in ACTIONS
                 if 0 <= r + dr < size and 0 <= c + dc < size and not visited[r + dr, c + dc]]
        if not fresh:
            stack.pop()
            continue
        nr, nc = fresh[rng.integers(len(fresh))]
        if nr == r:
            open_h[r, min(c, nc)] = True
        else:
            open_v[min(r, nr), c] = True
        visited[nr, nc] = True
        stack.append((nr, nc))
    walls = ([(open_h, r, c) for r, c in zip(*np.nonzero(~open_h))]
             + [(open_v, r, c) for r, c in zip(*np.nonzero(~open_v))])
    for k in rng.choice(len(walls), size=int(round(loop_fraction * len(walls))), replace=False):
        grid, r, c = walls[k]
        grid[r, c] = True
    return Maze(size, open_h, open_v, start=(0, 0), goal=(size - 1, size - 1))


# ----------------------------------------------------------------------------------------------
# The vectorised environment (same step/reset/infos conventions as stack_env.StackEnv)
# ----------------------------------------------------------------------------------------------
class MazeEnv:
    """num_envs copies of one maze, stepped together with tensor indexing (no loop over environments).

    Observation: one-hot of the agent's cell (size*size values). One-hot rather than (row, col) coordinates
    because the value of a cell in a maze is not a smooth function of its coordinates: two cells either side
    of a wall are close in coordinates but far apart in steps. With one-hot inputs the MLP can give every cell
    its own value and action preferences, and no input scaling is needed.
    Reward 1 on entering the goal, else 0. terminated at the goal; truncated after `episode_length` steps.
    Same-step autoreset: finished rows of the returned obs already show the start cell.
    """

    def __init__(self, maze: Maze, num_envs: int, episode_length: int, device: str | torch.device = "cpu"):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.maze = maze
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.device = torch.device(device)
        self.obs_dim = maze.size * maze.size
        self.single_observation_space = gym.spaces.Box(0.0, 1.0, (self.obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Discrete(len(ACTIONS))
        self.next_cell = torch.as_tensor(maze.next_cell_table(), device=self.device)
        self._eye = torch.eye(self.obs_dim, device=self.device)
        self.pos = torch.full((num_envs,), maze.start_cell, dtype=torch.int64, device=self.device)
        self.length = torch.zeros(num_envs, dtype=torch.int64, device=self.device)

    def observe(self, pos: torch.Tensor) -> torch.Tensor:
        return self._eye[pos]

    def reset(self, seed: int | None = None):
        """The maze and start are fixed, so `seed` has nothing to randomise; accepted for the gym signature."""
        self.pos.fill_(self.maze.start_cell)
        self.length.zero_()
        return self.observe(self.pos), {}

    def step(self, actions: torch.Tensor | np.ndarray):
        actions = torch.as_tensor(actions, device=self.device).long().reshape(-1)
        if actions.shape[0] != self.num_envs:
            raise ValueError(f"expected {self.num_envs} actions, got {actions.shape[0]}")
        if bool(((actions < 0) | (actions >= len(ACTIONS))).any()):
            raise ValueError(f"actions must be in 0..{len(ACTIONS) - 1} ({', '.join(ACTION_NAMES)}), "
                             f"got {actions.unique().tolist()}")
        self.pos = self.next_cell[self.pos, actions]
        self.length += 1
        terminated = self.pos == self.maze.goal_cell
        truncated = (self.length >= self.episode_length) & ~terminated
        reward = terminated.float()
        done = terminated | truncated
        final_obs = self.observe(self.pos)
        episode = {"r": reward.clone(), "l": self.length.float(), "success": terminated.float()}
        self.pos = torch.where(done, self.maze.start_cell, self.pos)
        self.length = torch.where(done, 0, self.length)
        infos = {"final_obs": final_obs, "_final_obs": done, "episode": episode, "_episode": done}
        return self.observe(self.pos), reward, terminated, truncated, infos


# ----------------------------------------------------------------------------------------------
# Training: PPO from ppo_stack.py with a categorical head
# ----------------------------------------------------------------------------------------------
@dataclass
class TrainArgs:
    """One PPO run on the 10 x 10 maze at horizon H (the rollout length, and the episode length as in the paper): a
    progress line, TensorBoard events under runs/, and the environment steps until the success over the last
    num_envs episodes reaches 0.9."""
    horizon: int = 40
    """H: PPO rollout length and episode length (the paper's setting)"""
    seed: int = 0
    """seed of the policy (torch); the maze is fixed by --maze-seed"""
    maze_seed: int = 0
    """seed of the maze layout"""
    loop_fraction: float = 0.3
    """fraction of a perfect maze's inner walls removed to make loops"""
    num_envs: int = 256
    """parallel environments; also the moving-average window (in finished episodes), as for the curriculum"""
    budget: int = 1_500_000
    """environment steps per run; a run that has not solved by then is reported as unsolved (it steps in whole
    rollouts of H * num_envs, so its steps_run may pass the budget; a solve after the budget does not count)"""
    solve_threshold: float = 0.9
    """moving-average success rate that counts as solved (the curriculum's stage threshold)"""
    learning_rate: float = 5e-3
    gamma: float = 0.99
    """gamma and GAE lambda as in the paper's PPO (docs/reference.md, PPO)"""
    gae_lambda: float = 0.95
    update_epochs: int = 2
    num_minibatches: int = 4
    ent_coef: float = 0.0
    """the paper's PPO uses 0"""
    norm_adv: bool = False
    """Off here: before the first success every advantage is critic noise, and normalising it to unit
    variance turns that noise into policy updates that collapse the entropy before the goal is ever seen
    (seen at H = 60: entropy 1.39 -> 0.4 in 0.5M steps without a success; with it off entropy stays 1.36)"""
    hidden: tuple[int, ...] = (64, 64)
    torch_threads: int = 1
    track: bool = True
    """TensorBoard logs under runs/ (train only)"""
    progress: bool = True


@dataclass
class RunResult:
    horizon: int
    seed: int
    solved: bool
    steps_to_solve: int | None
    shortest_path: int
    steps_run: int
    final_success: float
    greedy_path: list[int]
    greedy_reaches_goal: bool
    sampled_path: list[int]
    wall_s: float


class SuccessWindow:
    """Moving-average success over the last `window` finished episodes, in the order they finished.

    update() takes a whole rollout at once and returns the first step index t at which the average
    reached the threshold (with a full window), or None.
    """

    def __init__(self, window: int, threshold: float):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not 0.0 < threshold <= 1.0:
            raise ValueError(f"solve threshold must be in (0, 1], got {threshold}")
        self.window = window
        self.needed = math.ceil(threshold * window - 1e-9)
        self.recent = torch.zeros(0, dtype=torch.int64)

    @property
    def rate(self) -> float:
        return float(self.recent.float().mean()) if len(self.recent) else 0.0

    def update(self, success: torch.Tensor, done: torch.Tensor) -> int | None:
        outcomes = success[done].long().cpu()  # row-major: episodes ordered by step, then env
        steps = torch.nonzero(done)[:, 0].cpu()
        seq = torch.cat([self.recent, outcomes])
        csum = torch.cat([torch.zeros(1, dtype=torch.int64), seq.cumsum(0)])
        end = torch.arange(len(self.recent), len(seq)) + 1  # window ends just after each new episode
        count = csum[end] - csum[(end - self.window).clamp(min=0)]
        hit = (end >= self.window) & (count >= self.needed)
        self.recent = seq[-self.window:]
        return int(steps[hit.nonzero()[0, 0]]) if bool(hit.any()) else None


SEED_MAX = 2**32 - 1  # the seeds numpy and torch both take


def validate_maze(maze_seed: int, loop_fraction: float) -> None:
    """The maze's flags (train's and sweep's), before the maze is drawn."""
    if not 0 <= maze_seed <= SEED_MAX:
        raise ValueError(f"--maze-seed must be from 0 to 2**32 - 1, got {maze_seed}")
    if not (math.isfinite(loop_fraction) and 0.0 <= loop_fraction <= 1.0):
        raise ValueError(f"--loop-fraction must be in [0, 1], got {loop_fraction}")


def validate(args: TrainArgs) -> None:
    for name in ("horizon", "num_envs", "budget", "update_epochs", "num_minibatches", "torch_threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.num_minibatches > args.horizon * args.num_envs:
        raise ValueError(f"--num-minibatches {args.num_minibatches} exceeds the batch size horizon*num_envs "
                         f"= {args.horizon * args.num_envs}")
    for name in ("gamma", "gae_lambda"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    if not (math.isfinite(args.learning_rate) and args.learning_rate > 0):
        raise ValueError(f"--learning-rate must be finite and > 0, got {args.learning_rate}")
    if not 0.0 < args.solve_threshold <= 1.0:
        raise ValueError(f"--solve-threshold must be in (0, 1], got {args.solve_threshold}")
    if not (math.isfinite(args.ent_coef) and args.ent_coef >= 0):
        raise ValueError(f"--ent-coef must be >= 0 and finite, got {args.ent_coef}")
    if not 0 <= args.seed <= SEED_MAX:
        raise ValueError(f"--seed must be from 0 to 2**32 - 1, got {args.seed}")
    need = args.horizon * args.num_envs * (100 + 8) * 4  # the rollout's one-hot observations (10 x 10 cells) and the rest
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = math.inf
    if need > total:
        raise ValueError(f"--horizon {args.horizon} with --num-envs {args.num_envs:,}: the rollout needs about "
                         f"{need / 2**30:,.0f} GiB of memory; this machine has {total / 2**30:,.0f} GiB")
    validate_maze(args.maze_seed, args.loop_fraction)
    if not args.hidden or min(args.hidden) < 1:
        raise ValueError(f"--hidden must be one or more positive layer widths, got {args.hidden}")


def greedy_path(agent, maze: Maze, max_steps: int) -> tuple[list[int], bool]:
    """Cells visited by the deterministic (argmax) policy from the start, for at most max_steps steps."""
    env = MazeEnv(maze, 1, max_steps)
    obs, _ = env.reset()
    path = [maze.start_cell]
    with torch.no_grad():
        for _ in range(max_steps):
            action = agent.get_action_and_value(obs, deterministic=True)[0]
            obs, _, terminated, truncated, infos = env.step(action)
            path.append(int(infos["final_obs"][0].argmax()))
            if bool(terminated[0] | truncated[0]):
                return path, bool(terminated[0])
    return path, False


def sampled_path(agent, maze: Maze, max_steps: int, episodes: int = 64) -> list[int]:
    """Cells of a successful episode of the stochastic policy: the median-length one of `episodes` sampled
    episodes (median, not shortest, so that the picture is typical); [] if none reached the goal."""
    env = MazeEnv(maze, episodes, max_steps)
    obs, _ = env.reset()
    cells = [env.pos.clone()]
    ended = torch.zeros(episodes, dtype=torch.bool)
    success = torch.zeros(episodes, dtype=torch.bool)
    with torch.no_grad():
        for _ in range(max_steps):
            obs, _, terminated, truncated, infos = env.step(agent.get_action_and_value(obs)[0])
            cells.append(infos["final_obs"].argmax(1))
            success |= terminated & ~ended
            ended |= terminated | truncated
    if not bool(success.any()):
        return []
    cells = torch.stack(cells)  # [max_steps + 1, episodes]
    lengths = (cells == maze.goal_cell).int().argmax(0)  # first arrival at the goal
    winners = success.nonzero()[:, 0]
    order = winners[lengths[winners].argsort()]
    pick = int(order[len(order) // 2])
    return cells[: int(lengths[pick]) + 1, pick].tolist()


def train_run(args: TrainArgs, log_dir: str | None = None) -> RunResult:
    """One PPO run at horizon args.horizon; stops once solved or at the step budget."""
    validate(args)
    from ppo_stack import Agent, PPOConfig, compute_gae, ppo_update  # the project's one PPO

    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    maze = generate_maze(seed=args.maze_seed, loop_fraction=args.loop_fraction)
    L = maze.shortest_path_length()
    T, N = args.horizon, args.num_envs
    env = MazeEnv(maze, N, episode_length=T)
    # One-hot inputs are already on a unit scale: no observation normaliser.
    agent = Agent(env.obs_dim, env.single_action_space, hidden=args.hidden, normalize_obs=False)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    ppo = PPOConfig(update_epochs=args.update_epochs, minibatch_size=T * N // args.num_minibatches,
                    ent_coef=args.ent_coef, norm_adv=args.norm_adv, bounds_loss_coef=0.0)  # no bounds: categorical
    writer = None
    if log_dir is not None:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(log_dir)
        table = "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)

    obs_buf = torch.zeros(T, N, env.obs_dim)
    actions, logprobs, values, rewards = (torch.zeros(T, N) for _ in range(4))
    dones, successes = torch.zeros(T, N, dtype=torch.bool), torch.zeros(T, N, dtype=torch.bool)
    lengths = torch.zeros(T, N)
    window = SuccessWindow(N, args.solve_threshold)
    obs, _ = env.reset()
    start, last_print = time.time(), 0.0
    global_step, steps_to_solve = 0, None
    while global_step < args.budget:
        with torch.no_grad():
            for t in range(T):
                action, logprob, _, value = agent.get_action_and_value(obs)
                obs_buf[t], actions[t], logprobs[t], values[t] = obs, action, logprob, value
                obs, reward, terminated, truncated, infos = env.step(action)
                # Time-limit bootstrapping by the caller, as docs/interface.md asks of compute_gae users.
                if bool(truncated.any()):
                    reward = reward + args.gamma * truncated.float() * agent.get_value(infos["final_obs"])
                rewards[t], dones[t], successes[t] = reward, terminated | truncated, terminated
                lengths[t] = infos["episode"]["l"]
            next_value = agent.get_value(obs)
        hit = window.update(successes, dones)
        if hit is not None and global_step + (hit + 1) * N <= args.budget:
            steps_to_solve = global_step + (hit + 1) * N
            global_step = steps_to_solve
            break
        global_step += T * N
        advantages, returns = compute_gae(rewards, values, dones.float(), next_value, args.gamma, args.gae_lambda)
        batch = {"obs": obs_buf.reshape(T * N, -1), "actions": actions.reshape(-1), "logprobs": logprobs.reshape(-1),
                 "values": values.reshape(-1), "advantages": advantages.reshape(-1), "returns": returns.reshape(-1)}
        stats = ppo_update(agent, optimizer, batch, ppo)
        episode_len = float(lengths[dones].mean()) if bool(dones.any()) else float("nan")
        if writer is not None:
            writer.add_scalar("charts/success_rate", window.rate, global_step)
            writer.add_scalar("charts/episode_length", episode_len, global_step)
            writer.add_scalar("charts/SPS", global_step / (time.time() - start), global_step)
            for k, v in stats.items():
                writer.add_scalar(f"losses/{k}", v, global_step)
        if args.progress and (time.time() - last_print > 1.0 or global_step >= args.budget):
            last_print = time.time()
            sps = global_step / (time.time() - start)
            print(f"H={T} seed={args.seed} step {global_step:>9,}/{args.budget:,}  success(avg) {window.rate:.3f}  "
                  f"ep.len {episode_len:5.1f}  entropy {stats['entropy']:.2f}  SPS {sps:,.0f}", flush=True)
    path, reaches = greedy_path(agent, maze, T)
    sample = sampled_path(agent, maze, T)
    if writer is not None:
        writer.add_scalar("charts/success_rate", window.rate, global_step)
        writer.close()
    return RunResult(horizon=T, seed=args.seed, solved=steps_to_solve is not None, steps_to_solve=steps_to_solve,
                     shortest_path=L, steps_run=global_step, final_success=window.rate, greedy_path=path,
                     greedy_reaches_goal=reaches, sampled_path=sample, wall_s=time.time() - start)


# ----------------------------------------------------------------------------------------------
# Sweep over H: CSV of every run, printed table, figure in the style of the paper's Fig. maze-results
# ----------------------------------------------------------------------------------------------
@dataclass
class SweepArgs:
    """The paper's horizon study: PPO on the maze at every H of --horizons, --seeds runs each (in worker processes),
    the steps to solve against H; writes sweep.csv (resumable) and sweep.png to --out."""
    horizons: tuple[int, ...] = (12, 18, 24, 30, 40, 50, 60, 80, 120, 160, 240, 480)
    """H values; the default maze has L = 18, so this runs from below L to well above it"""
    seeds: int = 3
    """runs per H, seeds 0..seeds-1"""
    budget: int = 1_500_000
    """environment steps per run (as train's --budget)"""
    num_envs: int = 256
    out: str = "runs/maze_sweep"
    """folder for sweep.csv and sweep.png"""
    workers: int = 2
    """parallel processes (one torch thread each)"""
    maze_seed: int = 0
    loop_fraction: float = 0.3
    resume: bool = True
    """keep the runs already in OUT/sweep.csv and run only the missing ones (--no-resume: only into a folder
    without a sweep.csv; a sweep does not erase another's runs)"""


CSV_FIELDS = ["horizon", "seed", "solved", "steps_to_solve", "shortest_path", "steps_run", "final_success",
              "greedy_reaches_goal", "greedy_path", "sampled_path", "wall_s",
              "budget", "num_envs", "maze_seed", "loop_fraction"]
CONFIG_FIELDS = ("budget", "num_envs", "maze_seed", "loop_fraction")


def _result_row(result: RunResult, args: TrainArgs) -> dict:
    row = {k: v for k, v in asdict(result).items() if k in CSV_FIELDS}
    row.update(steps_to_solve="" if result.steps_to_solve is None else result.steps_to_solve,
               greedy_path=" ".join(map(str, result.greedy_path)),
               sampled_path=" ".join(map(str, result.sampled_path)), final_success=round(result.final_success, 4),
               wall_s=round(result.wall_s, 2), **{k: getattr(args, k) for k in CONFIG_FIELDS})
    return row


def _sweep_job(args: TrainArgs) -> dict:
    return _result_row(train_run(args), args)


def _init_worker() -> None:
    torch.set_num_threads(1)


def _parse_row(raw: dict) -> dict:
    row = dict(raw)
    for k in ("horizon", "seed", "shortest_path", "steps_run", "budget", "num_envs", "maze_seed"):
        row[k] = int(row[k])
    row["steps_to_solve"] = int(row["steps_to_solve"]) if row["steps_to_solve"] not in ("", None) else None
    for k in ("solved", "greedy_reaches_goal"):
        row[k] = str(row[k]) == "True"
    for k in ("final_success", "wall_s", "loop_fraction"):
        row[k] = float(row[k])
    for k in ("greedy_path", "sampled_path"):
        row[k] = [int(c) for c in str(row[k]).split()]
    return row


def _load_rows(csv_path: Path, config: dict) -> list[dict]:
    if not csv_path.exists():
        return []
    with open(csv_path, newline="") as f:
        reader = csv.DictReader(f)
        missing = set(CSV_FIELDS) - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"{csv_path} lacks columns {sorted(missing)} (written by another version?); "
                             "use another --out, or move the file away")
        rows = []
        for raw in reader:
            try:
                rows.append(_parse_row(raw))
            except (ValueError, TypeError, AttributeError) as e:  # a cut or hand-edited line
                raise ValueError(f"{csv_path} line {reader.line_num}: not a run's row ({type(e).__name__}: "
                                 f"{str(e)[:80]}); fix or delete that line, or use another --out") from None
    for row in rows:
        theirs = {k: row[k] for k in CONFIG_FIELDS}
        if theirs != config:
            raise ValueError(f"{csv_path} holds runs made with {theirs}, not {config}; "
                             "use another --out, or move the file away")
    return rows


def validate_sweep(args: SweepArgs) -> None:
    if not args.horizons or min(args.horizons) < 1:
        raise ValueError(f"--horizons must be one or more positive integers, got {args.horizons}")
    if len(set(args.horizons)) != len(args.horizons):
        raise ValueError(f"--horizons has repeated values: {args.horizons}")
    for name in ("seeds", "budget", "num_envs", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    validate_maze(args.maze_seed, args.loop_fraction)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {args.out}: exists and is not a folder")
    if not args.resume and (out / "sweep.csv").exists():
        raise ValueError(f"--no-resume with --out {args.out}: {out / 'sweep.csv'} holds another sweep's runs; "
                         "use another --out, or move the file away")
    for h in args.horizons:  # every run's settings, before anything is written or trained
        validate(replace(_sweep_base(args), horizon=h))


def _sweep_base(args: SweepArgs) -> TrainArgs:
    """The settings every run of a sweep shares (its H and seed set per run)."""
    return TrainArgs(maze_seed=args.maze_seed, loop_fraction=args.loop_fraction, num_envs=args.num_envs,
                     budget=args.budget, track=False, progress=False)


def run_sweep(args: SweepArgs) -> tuple[list[dict], int]:
    """Train every (H, seed) not yet in OUT/sweep.csv, appending each run as it finishes.
    Returns the rows of the requested (H, seed) pairs and how many of them were trained now."""
    validate_sweep(args)  # every run's settings too
    base = _sweep_base(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "sweep.csv"
    config = {k: getattr(base, k) for k in CONFIG_FIELDS}
    rows = _load_rows(csv_path, config) if args.resume else []
    done = {(r["horizon"], r["seed"]) for r in rows}
    # Longest horizons first: they cost the most per run, so the pool ends with short jobs.
    jobs = [replace(base, horizon=h, seed=s) for h in sorted(args.horizons, reverse=True)
            for s in range(args.seeds) if (h, s) not in done]
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows({**r, **{k: " ".join(map(str, r[k])) for k in ("greedy_path", "sampled_path")}} for r in rows)
    print(f"sweep: {len(jobs)} runs to do ({len(done)} already in {csv_path}), {args.workers} worker(s)", flush=True)
    start = time.time()

    def record(row: dict, k: int) -> None:
        with open(csv_path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=CSV_FIELDS).writerow(row)
        rows.append(_parse_row(row))
        result = (f"solved in {row['steps_to_solve']:,} steps" if row["solved"]
                  else f"unsolved after {row['steps_run']:,}")
        print(f"[{k}/{len(jobs)} {time.time() - start:6.0f}s] H={row['horizon']:<4} seed={row['seed']}  {result}  "
              f"(success {row['final_success']:.2f}, {row['wall_s']:.0f}s)", flush=True)

    if args.workers == 1:
        for k, job in enumerate(jobs, 1):
            record(_sweep_job(job), k)
    else:
        with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn"), initializer=_init_worker) as pool:
            futures = [pool.submit(_sweep_job, job) for job in jobs]
            for k, future in enumerate(as_completed(futures), 1):
                record(future.result(), k)
    wanted = {(h, s) for h in args.horizons for s in range(args.seeds)}
    rows = sorted((r for r in rows if (r["horizon"], r["seed"]) in wanted), key=lambda r: (r["horizon"], r["seed"]))
    return rows, len(jobs)


def summarize(rows: list[dict]) -> list[dict]:
    """Per H: runs, solved count and steps-to-solve statistics over the solved seeds."""
    table = []
    for h in sorted({r["horizon"] for r in rows}):
        runs = [r for r in rows if r["horizon"] == h]
        steps = np.array([r["steps_to_solve"] for r in runs if r["solved"]], dtype=float)
        stat = (lambda f: float(f(steps)) if len(steps) else None)
        table.append({"horizon": h, "runs": len(runs), "solved": len(steps), "mean": stat(np.mean),
                      "std": stat(np.std), "min": stat(np.min), "max": stat(np.max)})
    return table


def format_table(table: list[dict], shortest_path: int) -> str:
    fmt = (lambda v: "-" if v is None else f"{v / 1e6:.3f}M")
    lines = [f"shortest path L = {shortest_path}; steps to solve over the solved seeds (mean, std, min, max)",
             f"{'H':>5} {'solved':>7} {'mean':>9} {'std':>9} {'min':>9} {'max':>9}"]
    for t in table:
        lines.append(f"{t['horizon']:>5} {t['solved']:>3}/{t['runs']:<3} {fmt(t['mean']):>9} {fmt(t['std']):>9} "
                     f"{fmt(t['min']):>9} {fmt(t['max']):>9}")
    return "\n".join(lines)


def draw_maze(ax, maze: Maze, path: list[int] | None = None) -> None:
    """Walls as black lines, start green, goal red square, `path` as a line through cell centres."""
    from matplotlib.patches import Rectangle

    n = maze.size
    ax.plot([0, n, n, 0, 0], [0, 0, n, n, 0], "k-", lw=2)
    for r in range(n):
        for c in range(n):
            if c < n - 1 and not maze.open_h[r, c]:
                ax.plot([c + 1, c + 1], [r, r + 1], "k-", lw=2)
            if r < n - 1 and not maze.open_v[r, c]:
                ax.plot([c, c + 1], [r + 1, r + 1], "k-", lw=2)
    for (r, c), color in ((maze.start, "tab:green"), (maze.goal, "tab:red")):
        ax.add_patch(Rectangle((c + 0.1, r + 0.1), 0.8, 0.8, color=color))
    if path:
        ax.plot([p % n + 0.5 for p in path], [p // n + 0.5 for p in path], "-", color="tab:blue", lw=2.5, alpha=0.8)
    ax.set_xlim(-0.2, n + 0.2)
    ax.set_ylim(n + 0.2, -0.2)  # row 0 at the top, as in render()
    ax.set_aspect("equal")
    ax.axis("off")


def _path_to_show(rows: list[dict], table: list[dict]) -> tuple[dict, list[int], str] | None:
    """(run, path, caption) for the maze panel, from the solved runs at the H with the fewest mean steps to
    solve: the greedy (argmax) path where one reaches the goal, else a sampled successful episode. When the
    moving-average success first reaches 0.9 the policy is still stochastic, and with slack in H its argmax
    can bump a wall for ever (a wasted step costs little), so the sampled path is the usual case."""
    solved = [r for r in rows if r["solved"]]
    if not solved:
        return None
    mean = {t["horizon"]: t["mean"] for t in table if t["solved"]}
    best = min(mean, key=mean.get)
    at_best = sorted((r for r in solved if r["horizon"] == best), key=lambda r: r["seed"])
    for r in at_best:
        if r["greedy_reaches_goal"]:
            return r, r["greedy_path"], (f"greedy path after training ({len(r['greedy_path']) - 1} steps), "
                                         f"H = {best}, seed {r['seed']}")
    for r in at_best:
        if r["sampled_path"]:
            return r, r["sampled_path"], (f"sampled episode after training ({len(r['sampled_path']) - 1} steps), "
                                          f"H = {best}, seed {r['seed']}\n"
                                          "(the argmax policy does not reach the goal)")
    return None


def plot_sweep(rows: list[dict], maze: Maze, png_path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = summarize(rows)
    L = maze.shortest_path_length()
    budget = max(r["budget"] for r in rows)
    shown = _path_to_show(rows, table)
    fig, (ax_maze, ax) = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [1, 1.5]})
    draw_maze(ax_maze, maze, shown[1] if shown else None)
    ax_maze.set_title(f"{maze.size}x{maze.size} maze, L = {L}" + (f"\n{shown[2]}" if shown else ""), fontsize=9)
    solved = [r for r in rows if r["solved"]]
    unsolved = [r for r in rows if not r["solved"]]
    ax.scatter([r["horizon"] for r in solved], [r["steps_to_solve"] for r in solved], s=12, color="tab:blue",
               alpha=0.4, label="one seed")
    ax.scatter([r["horizon"] for r in unsolved], [budget] * len(unsolved), marker="x", s=40, color="tab:red",
               label=f"unsolved within budget ({budget / 1e6:g}M)")
    stats = [t for t in table if t["solved"]]
    ax.errorbar([t["horizon"] for t in stats], [t["mean"] for t in stats], yerr=[t["std"] for t in stats],
                fmt="o-", color="tab:blue", capsize=3, label="mean ± std over solved seeds")
    for t in table:
        ax.annotate(f"{t['solved']}/{t['runs']}", (t["horizon"], budget), textcoords="offset points", xytext=(0, 8),
                    ha="center", fontsize=7)
    ax.axvline(L, color="gray", ls="--", lw=1, label=f"H = L = {L}")
    ax.axhline(budget, color="tab:red", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xticks([t["horizon"] for t in table], [str(t["horizon"]) for t in table], fontsize=8)
    ax.minorticks_off()
    ax.set_xlabel("horizon length H (= episode length)")
    ax.set_ylabel("environment steps to solve (success ≥ 0.9)")
    ax.set_ylim(0, budget * 1.12)
    ax.legend(fontsize=7, loc="upper right", bbox_to_anchor=(1.0, 0.9))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90, bbox_inches="tight")
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
def main_train(args: TrainArgs) -> RunResult:
    validate(args)  # before anything is printed
    maze = generate_maze(seed=args.maze_seed, loop_fraction=args.loop_fraction)
    print(maze.render())
    print(f"shortest path L = {maze.shortest_path_length()} (BFS); horizon H = {args.horizon}")
    log_dir = f"runs/maze_H{args.horizon}_s{args.seed}_{int(time.time())}" if args.track else None
    result = train_run(args, log_dir)
    verdict = (f"solved after {result.steps_to_solve:,} env steps" if result.solved
               else f"unsolved within {args.budget:,} steps")
    print(f"{verdict}; moving-average success {result.final_success:.3f}; {result.wall_s:.1f}s")
    print(f"greedy policy {'reaches' if result.greedy_reaches_goal else 'does not reach'} the goal "
          f"in {len(result.greedy_path) - 1} steps:")
    print(maze.render(result.greedy_path))
    if result.sampled_path:
        print(f"a sampled successful episode of the stochastic policy ({len(result.sampled_path) - 1} steps):")
        print(maze.render(result.sampled_path))
    if log_dir:
        print(f"TensorBoard logs: {log_dir}")
    return result


def main_sweep(args: SweepArgs) -> list[dict]:
    validate_sweep(args)  # before anything is printed (run_sweep checks every run's settings too)
    maze = generate_maze(seed=args.maze_seed, loop_fraction=args.loop_fraction)
    L = maze.shortest_path_length()
    print(maze.render())
    print(f"shortest path L = {L} (BFS); horizons {list(args.horizons)}; seeds {args.seeds}; budget {args.budget:,}")
    start = time.time()
    rows, trained = run_sweep(args)
    wall = time.time() - start
    print(format_table(summarize(rows), L))
    png = Path(args.out) / "sweep.png"
    plot_sweep(rows, maze, png)
    print(f"wrote {Path(args.out) / 'sweep.csv'} and {png}")
    print(f"sweep wall time: {wall:.1f}s ({trained} of the {len(rows)} runs trained now, {args.workers} worker(s))")
    return rows


if __name__ == "__main__":  # exit status: 0 done, 1 refused (one line), 2 a flag that cannot be parsed, 130 interrupted
    from ppo_stack import ppo_io  # tyro's parse errors in one line

    args = ppo_io.one_line_cli("maze_toy.py", lambda: tyro.extras.subcommand_cli_from_dict(
        {"train": TrainArgs, "sweep": SweepArgs}))
    try:
        main_train(args) if isinstance(args, TrainArgs) else main_sweep(args)
    except ValueError as e:
        raise SystemExit(f"maze_toy.py: error: {e}")
    except KeyboardInterrupt:
        print("maze_toy.py: interrupted (a sweep keeps the runs it finished in its sweep.csv)", file=sys.stderr,
              flush=True)
        raise SystemExit(130)
