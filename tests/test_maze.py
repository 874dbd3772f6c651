"""Tests for maze_toy.py: the maze, its environment, the success window, training and the sweep files."""

import csv
import dataclasses

import numpy as np
import pytest
import torch

from maze_toy import (ACTIONS, MazeEnv, SuccessWindow, SweepArgs, TrainArgs, generate_maze, main_sweep,
                      train_run)



def relaxation_distances(maze) -> np.ndarray:
    """Shortest step counts to the goal by Bellman-Ford relaxation on the wall arrays (independent of BFS)."""
    n = maze.size
    dist = np.full((n, n), np.inf)
    dist[maze.goal] = 0
    for _ in range(n * n):
        new = dist.copy()
        new[:, :-1] = np.minimum(new[:, :-1], np.where(maze.open_h, dist[:, 1:] + 1, np.inf))
        new[:, 1:] = np.minimum(new[:, 1:], np.where(maze.open_h, dist[:, :-1] + 1, np.inf))
        new[:-1, :] = np.minimum(new[:-1, :], np.where(maze.open_v, dist[1:, :] + 1, np.inf))
        new[1:, :] = np.minimum(new[1:, :], np.where(maze.open_v, dist[:-1, :] + 1, np.inf))
        if np.array_equal(new, dist):
            break
        dist = new
    return dist


@pytest.mark.parametrize("seed,loop_fraction", [(0, 0.3), (1, 0.3), (2, 0.0), (3, 1.0)])
def test_maze_is_solvable_and_L_matches_independent_shortest_path(seed, loop_fraction):
    maze = generate_maze(size=10, seed=seed, loop_fraction=loop_fraction)
    L = maze.shortest_path_length()
    ref = relaxation_distances(maze)
    assert np.isfinite(ref).all(), "every cell must be reachable"
    assert L == ref[maze.start]
    assert np.array_equal(maze.bfs_distances().reshape(10, 10), ref)
    assert L >= 18  # Manhattan distance corner to corner
    if loop_fraction == 0.0:  # a perfect maze is a spanning tree: 99 passages
        assert maze.open_h.sum() + maze.open_v.sum() == 99
    if loop_fraction == 1.0:  # no inner walls left
        assert maze.open_h.all() and maze.open_v.all() and L == 18


def test_maze_is_fixed_by_its_seed():
    a, b, c = generate_maze(seed=5), generate_maze(seed=5), generate_maze(seed=6)
    assert np.array_equal(a.open_h, b.open_h) and np.array_equal(a.open_v, b.open_v)
    assert not (np.array_equal(a.open_h, c.open_h) and np.array_equal(a.open_v, c.open_v))


def test_walls_block_and_open_passages_move():
    maze = generate_maze(seed=0)
    n = maze.size
    cells = torch.arange(n * n).repeat_interleave(4)
    actions = torch.arange(4).repeat(n * n)
    env = MazeEnv(maze, len(cells), episode_length=100)
    env.reset()
    env.pos = cells.clone()
    obs, reward, terminated, truncated, infos = env.step(actions)
    moved_to = infos["final_obs"].argmax(1)
    for cell, a, got in zip(cells.tolist(), actions.tolist(), moved_to.tolist()):
        r, c = divmod(cell, n)
        dr, dc = ACTIONS[a]
        nr, nc = r + dr, c + dc
        inside = 0 <= nr < n and 0 <= nc < n
        if inside and dr:
            open_ = maze.open_v[min(r, nr), c]
        elif inside:
            open_ = maze.open_h[r, min(c, nc)]
        else:
            open_ = False
        assert got == (nr * n + nc if open_ else cell), (r, c, a)
    blocked = (moved_to == cells).sum().item()
    assert 0 < blocked < len(cells)


def test_reward_and_termination_at_goal():
    maze = generate_maze(seed=0)
    dist = maze.bfs_distances()
    table = maze.next_cell_table()
    # a neighbour of the goal and the action that steps into it
    nb, act = next((s, a) for s in range(100) for a in range(4) if dist[s] == 1 and table[s, a] == maze.goal_cell)
    env = MazeEnv(maze, 3, episode_length=50)
    env.reset()
    env.pos = torch.tensor([nb, nb, maze.start_cell])
    wrong = next(a for a in range(4) if table[nb, a] != maze.goal_cell)
    obs, reward, terminated, truncated, infos = env.step(torch.tensor([act, wrong, 0]))
    assert reward.tolist() == [1.0, 0.0, 0.0]
    assert terminated.tolist() == [True, False, False] and not truncated.any()
    assert infos["final_obs"][0].argmax() == maze.goal_cell
    assert infos["episode"]["success"][0] == 1.0 and infos["_episode"].tolist() == [True, False, False]
    assert obs[0].argmax() == maze.start_cell  # same-step autoreset
    assert obs.sum(1).tolist() == [1.0, 1.0, 1.0]  # one-hot


def test_truncation_after_episode_length():
    maze = generate_maze(seed=0)
    env = MazeEnv(maze, 2, episode_length=7)
    env.reset()
    up = torch.zeros(2, dtype=torch.long)  # the start is in the top row: "up" always bumps the border
    for t in range(7):
        obs, reward, terminated, truncated, infos = env.step(up)
        assert not terminated.any() and reward.sum() == 0
        assert truncated.all() == (t == 6)
    assert infos["episode"]["l"].tolist() == [7.0, 7.0] and infos["episode"]["success"].sum() == 0
    assert env.length.tolist() == [0, 0]


def test_following_bfs_distances_reaches_goal_in_L_steps():
    maze = generate_maze(seed=1)
    dist, table, L = maze.bfs_distances(), maze.next_cell_table(), maze.shortest_path_length()
    env = MazeEnv(maze, 1, episode_length=L)
    env.reset()
    pos = maze.start_cell
    for t in range(L):
        a = int(np.argmin(dist[table[pos]]))
        obs, reward, terminated, truncated, infos = env.step(torch.tensor([a]))
        pos = table[pos, a]
    assert terminated.item() and reward.item() == 1.0 and not truncated.item()


def test_bad_inputs_raise_value_error(tmp_path):
    maze = generate_maze(seed=0)
    with pytest.raises(ValueError, match="loop_fraction"):
        generate_maze(loop_fraction=1.5)
    with pytest.raises(ValueError, match="size"):
        generate_maze(size=1)
    with pytest.raises(ValueError, match="episode_length"):
        MazeEnv(maze, 4, episode_length=0)
    env = MazeEnv(maze, 2, episode_length=5)
    env.reset()
    with pytest.raises(ValueError, match="actions must be in 0..3"):
        env.step(torch.tensor([0, 4]))
    with pytest.raises(ValueError, match="horizons"):
        main_sweep(SweepArgs(horizons=()))
    with pytest.raises(ValueError, match="--num-envs"):
        train_run(TrainArgs(num_envs=0))
    with pytest.raises(ValueError, match="--solve-threshold must be in"):
        train_run(TrainArgs(solve_threshold=1.5))
    with pytest.raises(ValueError, match="--ent-coef must be >= 0"):
        train_run(TrainArgs(ent_coef=-0.1))
    with pytest.raises(ValueError, match="--num-minibatches 4 exceeds the batch size horizon"):  # the short H, at once
        main_sweep(SweepArgs(horizons=(100, 2), num_envs=1, out=str(tmp_path / "never")))
    assert not (tmp_path / "never").exists()  # refused before anything was written
    afile = tmp_path / "a_file"
    afile.write_text("")
    with pytest.raises(ValueError, match="exists and is not a folder"):
        main_sweep(SweepArgs(horizons=(10,), out=str(afile)))


def test_success_window_finds_first_step_with_full_window_at_threshold():
    w = SuccessWindow(window=4, threshold=0.75)
    done = torch.tensor([[True, True], [False, True], [True, True]])
    success = torch.tensor([[False, True], [False, True], [True, False]])
    # finished in order: F T | T | T F -> windows end at 4th episode (step 2): F T T T = 0.75
    assert w.update(success, done) == 2
    w = SuccessWindow(window=4, threshold=0.75)
    assert w.update(torch.tensor([[True, True]]), torch.tensor([[True, True]])) is None  # window not yet full
    # T T | F T (step 0) -> the window T T F T reaches 0.75 at step 0 of the second rollout
    assert w.update(torch.tensor([[False, True], [True, False]]), torch.tensor([[True, True], [True, True]])) == 0
    assert w.rate == pytest.approx(0.5)


def test_short_training_solves_at_generous_horizon_reproducibly():
    args = TrainArgs(horizon=120, seed=0, budget=1_000_000, track=False, progress=False)
    result = train_run(args)
    assert result.solved, result
    assert result.final_success >= 0.9 and result.steps_to_solve <= 1_000_000
    assert result.steps_run == result.steps_to_solve  # stops once solved
    maze = generate_maze(seed=0)
    path, table = result.sampled_path, maze.next_cell_table()
    assert path[0] == maze.start_cell and path[-1] == maze.goal_cell and len(path) - 1 <= 120
    assert all(b in table[a] for a, b in zip(path, path[1:]))  # each step is a legal move (or a bump)
    assert len(path) - 1 >= maze.shortest_path_length()
    again = train_run(args)  # same seed, CPU: the same run
    assert again.steps_to_solve == result.steps_to_solve
    assert (again.greedy_path, again.sampled_path) == (result.greedy_path, path)


def test_training_cannot_solve_below_shortest_path():
    L = generate_maze(seed=0).shortest_path_length()
    result = train_run(TrainArgs(horizon=L - 1, seed=0, budget=100_000, track=False, progress=False))
    assert not result.solved and result.steps_to_solve is None
    assert result.final_success == 0.0
    assert result.steps_run >= 100_000
    assert not result.greedy_reaches_goal


def test_tiny_sweep_writes_csv_and_png(tmp_path, capsys):
    args = SweepArgs(horizons=(10, 30), seeds=2, budget=10_000, num_envs=64, out=str(tmp_path), workers=1)
    rows = main_sweep(args)
    with open(tmp_path / "sweep.csv", newline="") as f:
        reader = csv.DictReader(f)
        got = list(reader)
    assert {"horizon", "seed", "solved", "steps_to_solve", "shortest_path"} <= set(reader.fieldnames)
    assert sorted((int(r["horizon"]), int(r["seed"])) for r in got) == [(10, 0), (10, 1), (30, 0), (30, 1)]
    assert all(int(r["shortest_path"]) == 18 for r in got)
    assert all(r["solved"] == "False" and r["steps_to_solve"] == "" for r in got if int(r["horizon"]) == 10)
    assert (tmp_path / "sweep.png").stat().st_size > 10_000
    assert "sweep wall time" in capsys.readouterr().out
    main_sweep(args)  # resume: nothing left to run, same rows
    assert "0 runs to do (4 already" in capsys.readouterr().out
    assert len(rows) == 4
    with pytest.raises(ValueError, match="budget"):  # resuming with another budget would mix configurations
        main_sweep(SweepArgs(horizons=(10,), seeds=1, budget=20_000, num_envs=64, out=str(tmp_path), workers=1))
    before = (tmp_path / "sweep.csv").read_bytes()
    with pytest.raises(ValueError, match="--no-resume with --out .*sweep.csv holds another sweep's runs"):
        main_sweep(dataclasses.replace(args, resume=False))
    assert (tmp_path / "sweep.csv").read_bytes() == before  # not erased
