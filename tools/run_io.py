"""What ppo_stack.train uses around the PPO, and a reader of the PPO can skip: processes and devices, checkpoints
and run directories, progress and TensorBoard. ppo_stack.py loads this file when it is imported (a checkout's
copy, or the one a wheel installs) and calls it as `run_io`; it imports nothing from ppo_stack.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import math
import os
import random
import signal
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.distributed as dist


# ----------------------------------------------------------------------------------------------
# Processes and devices (the torch.distributed helpers are no-ops in a single process)
# ----------------------------------------------------------------------------------------------
def dist_on() -> bool:
    return dist.is_available() and dist.is_initialized()


def world_size() -> int:
    return dist.get_world_size() if dist_on() else 1


def all_reduce_(t: torch.Tensor, op=None) -> torch.Tensor:
    if dist_on():
        dist.all_reduce(t, op=op or dist.ReduceOp.SUM)
    return t


def all_gather_rows(x: torch.Tensor) -> torch.Tensor:
    """Concatenate every rank's [k_r, F] rows in rank order (k_r may differ between ranks)."""
    if not dist_on():
        return x
    parts = [None] * world_size()
    dist.all_gather_object(parts, x.cpu())
    return torch.cat(parts).to(x.device)


def setup_distributed(args) -> tuple[int, int, int]:
    """(rank, world size, local rank) under torchrun; (0, 1, 0) otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if world > 1 and not dist_on():
        use_cuda = resolve_device(args, local_rank).startswith("cuda")
        if use_cuda:
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return rank, world, local_rank


def resolve_device(args, local_rank: int) -> str:
    if args.device != "auto":
        return args.device
    return f"cuda:{local_rank}" if args.backend == "warp" else "cpu"


def cpu_share(requested: int) -> int:
    per_node = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    return requested or max(1, (os.cpu_count() or 1) // per_node)


@contextlib.contextmanager
def torch_threads(n: int):
    """The block runs with n torch CPU threads (0: as it is), then the count is restored. The rollout's torch ops
    are small; with more threads, torch's idle workers wait spinning while MuJoCo's threads step the physics."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# ----------------------------------------------------------------------------------------------
# Checkpoints and run directories
# ----------------------------------------------------------------------------------------------
def load_checkpoint(path: str, flag: str) -> dict:
    """A checkpoint of this trainer, or a one-line ValueError saying what the path is instead."""
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path}: is a directory; pass a checkpoint file such as {Path(path) / 'best.pt'}")
    if not os.path.isfile(path):
        raise ValueError(f"{flag} {path}: checkpoint does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated, corrupt, or not a torch file at all
        raise ValueError(f"{flag} {path}: not a readable checkpoint ({type(e).__name__}: {str(e)[:80]})") from None
    if not isinstance(ckpt, dict) or not {"args", "agent", "curriculum"} <= set(ckpt):
        raise ValueError(f"{flag} {path}: not a checkpoint of ppo_stack.py (no args/agent/curriculum)")
    if flag == "--resume" and ckpt.get("policy_only"):
        raise ValueError(f"--resume {path}: a policy-only export (no optimiser or environment state) can be "
                         "evaluated with --eval, or trained on with --init-from, not resumed")
    return ckpt


def rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)


def save_atomic(obj: dict, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)  # a reader never sees a half-written checkpoint


def _to_cpu(x):
    if isinstance(x, torch.Tensor):
        return x.detach().cpu()
    if isinstance(x, dict):
        return {k: _to_cpu(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_to_cpu(v) for v in x)
    return x


def policy_export(args: dict, agent_state: dict, stage: int, global_step: int, elapsed: float,
                  success_window: float) -> dict:
    """What --eval needs and nothing more (no optimiser, no env state): weights, normalisers, args, stage."""
    return {"args": args, "agent": agent_state, "policy_only": True, "curriculum": {"stage": stage, "successes": []},
            "global_step": global_step, "elapsed": elapsed, "success_window": success_window}


def save_checkpoint(path: Optional[Path], shared: dict, mine: dict, rank: int, world: int) -> None:
    """Collective under torch.distributed: every rank sends its part (`mine`: RNG, env state, next observation),
    and rank 0 writes `shared` with every rank's part atomically (nothing where path is None)."""
    mine = _to_cpu(mine)
    ranks = [None] * world if rank == 0 else None
    if dist_on():
        dist.gather_object(mine, ranks, dst=0)
    else:
        ranks = [mine]
    if rank == 0 and path is not None:
        save_atomic({**shared, "world_size": world, "ranks": ranks}, path)


def save_policy(run, path: Path, success_window: float) -> None:
    save_atomic(policy_export(asdict(run.args), run.agent.state_dict(), run.curriculum.stage, run.global_step,
                              run.elapsed, success_window), path)


def restore_rank_state(ckpt: dict, rank: int, world: int, env, device: torch.device) -> Optional[torch.Tensor]:
    """This rank's RNG and env state from the checkpoint; None (fresh episodes) if that is impossible."""
    ranks = ckpt.get("ranks") or []
    if ckpt.get("world_size") != world or rank >= len(ranks):
        print(f"[ppo] warning: checkpoint written by {ckpt.get('world_size')} processes, resuming with {world}: "
              f"environments restart with fresh episodes and new RNG streams", flush=True)
        return None
    state = ranks[rank]
    set_rng_state(state["rng"], device)
    if state["env"] is None or not hasattr(env, "load_state_dict"):
        print("[ppo] warning: the environment has no state_dict()/load_state_dict(): environments restart with "
              "fresh episodes, so the resumed run will not match an uninterrupted one exactly", flush=True)
        return None
    env.load_state_dict(state["env"])
    return state["next_obs"].to(device)


_auto_names = itertools.count()


def auto_run_name(args) -> str:
    """<exp_name>__<curriculum>__<seed>__<date-time>_<pid>_<n>: unique across processes and within one."""
    stamp = f"{time.strftime('%Y%m%d-%H%M%S')}_{os.getpid()}_{next(_auto_names)}"
    return f"{args.exp_name}__{args.curriculum}__{args.seed}__{stamp}"


def run_dir_for(args) -> Path:
    """The checkpoint's directory when resuming; else runs/<run name>."""
    if args.resume:
        return Path(args.resume).parent
    return Path(args.runs_dir) / (args.run_name or auto_run_name(args))


def check_run_dir(args) -> None:
    """A run directory belongs to one run: refuse to start a new run in one that holds a run already, and to resume
    a checkpoint older than the directory's newest (resuming rewrites last.pt and final.pt and drops the
    TensorBoard events after its step)."""
    if args.resume:
        resumed = Path(args.resume)
        step = load_checkpoint(args.resume, "--resume")["global_step"]
        for newer in (resumed.parent / name for name in ("last.pt", "final.pt")):
            if newer.is_file() and newer.resolve() != resumed.resolve():
                newer_step = load_checkpoint(str(newer), "--resume")["global_step"]
                if newer_step > step:
                    raise ValueError(f"--resume {args.resume}: {newer} is newer (step {newer_step:,} against {step:,}) "
                                     f"and resuming would overwrite it; resume {newer}, or copy {resumed.name} to a "
                                     f"directory of its own and resume it there, or start a new run from it with "
                                     f"--init-from")
        return
    runs = Path(args.runs_dir)
    existing = next((p for p in [runs, *runs.parents] if p.exists()), Path("."))
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--runs-dir {args.runs_dir}: {existing} is not a writable directory")
    if args.run_name is None:  # an automatic name is a new directory
        return
    run_dir = run_dir_for(args)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--runs-dir/--run-name: {run_dir} exists and is not a directory")
    held = sorted(p.name for p in run_dir.glob("*") if p.suffix == ".pt" or p.name.startswith("events.out"))
    if held:
        raise ValueError(f"{run_dir} already holds a run ({', '.join(held[:3])}); choose another --run-name, or "
                         f"continue it with --resume {run_dir / 'last.pt'}")


def open_run_dir(args, world: int, global_step: int):
    """runs/<run name>/ (the checkpoint's directory when resuming) and its TensorBoard writer."""
    from torch.utils.tensorboard import SummaryWriter

    run_dir = run_dir_for(args)
    run_dir.mkdir(parents=True, exist_ok=True)
    # purge what a run logged after its checkpoint (the checkpoint's own step stays)
    writer = SummaryWriter(str(run_dir), purge_step=global_step + 1 if args.resume else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" +
                    "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()) + f"\n|world_size|{world}|")
    return run_dir, writer


# ----------------------------------------------------------------------------------------------
# Progress: Ctrl-C, timers, the progress line, TensorBoard
# ----------------------------------------------------------------------------------------------
class GracefulStop:
    """First Ctrl-C (or SIGTERM): finish the current update, save last.pt and exit. Second: abort."""

    def __init__(self):
        self.requested, self._old = False, {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\n[ppo] stop requested: finishing this update, saving last.pt (Ctrl-C again aborts)", flush=True)

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)


class Timer:
    """Accumulated wall time per phase; synchronises CUDA so GPU work is charged to the right phase."""

    def __init__(self, device: torch.device):
        self.device, self.totals = device, collections.defaultdict(float)

    @contextlib.contextmanager
    def __call__(self, name: str):
        self._sync()
        t0 = time.perf_counter()
        yield
        self._sync()
        self.totals[name] += time.perf_counter() - t0

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


def fmt_time(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def fmt_value(x: float, spec: str) -> str:
    """x formatted, or "-" when it is not finite (an update in which no episode ended, an empty window)."""
    return format(x, spec) if math.isfinite(x) else "-"


def start_banner(args, run, run_dir: Optional[Path], world: int, h: int, mb: int) -> str:
    """The first line a run prints: where, on what, and the update's shape (H, minibatch mb)."""
    rollout = h * args.num_envs
    per_update = f"{rollout:,}" + (" (at this stage)" if args.horizon_curriculum else "")
    updates = max(0, math.ceil((args.total_timesteps - run.global_step) / rollout))
    return (f"[ppo] {run_dir} | device {run.obs.device}, torch threads "
            f"{torch.get_num_threads()}, {world} process(es) | {args.num_envs} envs x H {h} = {per_update} "
            f"samples per update, {max(1, round(rollout / mb))} minibatches of ~{mb:,}, {args.update_epochs} epochs | "
            f"{'resuming at ' + format(run.global_step, ',') + ' steps, ' if run.global_step else ''}"
            f"{'weights from ' + args.init_from + f', stage {run.curriculum.stage}, ' if args.init_from else ''}"
            f"{updates:,} updates to {run.global_step + updates * rollout:,} steps (--total-timesteps "
            f"{args.total_timesteps:,})")


def progress_line(r: dict, total: int, num_objects: int, elapsed: float) -> str:
    eta = max(0, total - r["global_step"]) / max(r["sps"], 1e-9)
    return (f"[ppo] step {r['global_step']:,}/{total:,} | SPS {r['sps']:,.0f} | stage {r['stage']}/{num_objects} | "
            f"success {fmt_value(r['success_window'], '.2f')} ({r['window_episodes']} ep) | "
            f"ep_len {fmt_value(r.get('l', math.nan), '.1f')}"
            f" | H {r['horizon']} | elapsed {fmt_time(elapsed)} | ETA {fmt_time(eta)}"
            + (f" | -> stage {r['next_stage']}" if r["next_stage"] != r["stage"] else ""))


# TensorBoard tag of each per-update record entry; reward/<term> and success_stage_<S> are added as they come.
TB_TAGS = {"stage": "curriculum/stage", "success_window": "curriculum/success_window", "horizon": "charts/horizon",
           "episode_length_limit": "charts/episode_length_limit", "sps": "charts/SPS", "elapsed_s": "charts/elapsed_s", "env_sps": "charts/env_SPS",
           "sim_resets": "charts/sim_resets", "episodes": "charts/episodes", "learning_rate": "charts/learning_rate",
           "ent_coef": "charts/ent_coef", "switched": "charts/switched",
           "r": "charts/episodic_return", "l": "charts/episodic_length", "success": "charts/success",
           "ee_to_object": "charts/ee_to_object", "object_lift": "charts/object_lift", "policy_loss": "losses/policy_loss",
           "value_loss": "losses/value_loss", "entropy": "losses/entropy", "approx_kl": "losses/approx_kl",
           "clipfrac": "losses/clipfrac", "explained_variance": "losses/explained_variance",
           "bounds_loss": "losses/bounds_loss"}


def log_update(writer, record: dict, step: int) -> None:
    for k, v in record.items():
        tag = TB_TAGS.get(k) or (k if k.startswith("reward/") else f"charts/{k}" if k.startswith("success_stage_")
                                 else None)
        if tag is not None and isinstance(v, (int, float)) and math.isfinite(v):
            writer.add_scalar(tag, v, step)
