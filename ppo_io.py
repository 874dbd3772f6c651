"""What ppo_stack.train uses around the PPO, and a reader of the PPO can skip: processes and devices, checkpoints
and run directories, progress and TensorBoard. ppo_stack.py imports it as a plain module; it imports nothing from
ppo_stack.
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
# Command lines: tyro's boxed parse errors as one line
# ----------------------------------------------------------------------------------------------
def one_line_cli(prog: str, parse):
    """parse() (a tyro command line) with a flag tyro cannot parse (a bad type, an unknown flag or choice) told in one
    line, `prog: error: ...`, exit status 2, instead of tyro's box; --help and the rest are tyro's."""
    import io
    import sys

    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf):
            out = parse()
    except SystemExit as e:
        text = buf.getvalue()
        if e.code in (0, None) or "\u2502" not in text:
            sys.stderr.write(text)
            raise
        print(f"{prog}: error: {_tyro_message(text)}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    sys.stderr.write(buf.getvalue())
    return out


def _tyro_message(text: str) -> str:
    """The first section of tyro's error box, and the flag's usage line where it has one, as one line."""
    sections, current = [], []
    for line in text.splitlines():
        if "\u2502" not in line:  # the box's top and bottom edges
            continue
        inner = line.strip().strip("\u2502").strip()
        if inner and set(inner) <= {"\u2500"}:
            sections.append(current)
            current = []
        elif inner:
            current.append(inner)
    sections.append(current)
    message = " ".join(" ".join(sections[0]).split())
    usage = next((sec[1] for sec in sections[1:] if len(sec) > 1 and sec[0] == "Argument helptext:"), None)
    return message + (f" (usage: {usage}; see --help)" if usage else " (see --help)")


# ----------------------------------------------------------------------------------------------
# Checkpoints and run directories
# ----------------------------------------------------------------------------------------------
def load_checkpoint(path: str, flag: str) -> dict:
    """A checkpoint of this trainer, or a one-line ValueError saying what the path is instead."""
    ckpt, problem = read_checkpoint(path, resume=flag == "--resume")
    if problem is not None:
        raise ValueError(f"{flag} {path}: {problem}")
    return ckpt


def read_checkpoint(path: str, resume: bool = False) -> tuple[Optional[dict], Optional[str]]:
    """(checkpoint, None), or (None, what is wrong with the file at path): missing, a directory, unreadable, not this
    trainer's, or holding the wrong kinds of values (with resume: also what a resume needs)."""
    if os.path.isdir(path):
        return None, f"is a directory; pass a checkpoint file such as {Path(path) / 'best.pt'}"
    if not os.path.isfile(path):
        return None, "checkpoint does not exist"
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated, corrupt, or not a torch file at all
        return None, f"not a readable checkpoint ({type(e).__name__}: {str(e)[:80]})"
    if not isinstance(ckpt, dict) or not {"args", "agent", "curriculum"} <= set(ckpt):
        return None, "not a checkpoint of ppo_stack.py (no args/agent/curriculum)"
    problem = contents_problem(ckpt)
    if problem is None and resume:
        if ckpt.get("policy_only"):
            problem = ("a policy-only export (no optimiser or environment state) can be evaluated with --eval, or "
                       "trained on with --init-from, not resumed")
        else:
            problem = resume_problem(ckpt)
    return (None, problem) if problem is not None else (ckpt, None)


def _non_finite(tensors: dict) -> Optional[str]:
    """The name of the first floating-point tensor of `tensors` holding a NaN or an infinity, or None."""
    floats = {k: v for k, v in tensors.items() if isinstance(v, torch.Tensor) and v.is_floating_point()}
    if not floats or bool(torch.stack([torch.isfinite(v).all() for v in floats.values()]).all()):
        return None
    return next(k for k, v in floats.items() if not bool(torch.isfinite(v).all()))


def contents_problem(ckpt: dict) -> Optional[str]:
    """What is wrong with the values of a dict that has a checkpoint's keys (a damaged or hand-made file), or None."""
    if not isinstance(ckpt["args"], dict) or not all(isinstance(k, str) for k in ckpt["args"]):
        return "not a checkpoint of ppo_stack.py (its args are not a dict of settings)"
    agent = ckpt["agent"]
    if not isinstance(agent, dict) or not agent or not all(isinstance(v, torch.Tensor) for v in agent.values()):
        return "not a checkpoint of ppo_stack.py (its agent is not a network's state, a dict of tensors)"
    if (bad := _non_finite(agent)) is not None:
        return f"its network holds non-finite values ({bad}): saved from a run that had diverged"
    cur = ckpt["curriculum"]
    stage = cur.get("stage") if isinstance(cur, dict) else None
    if (not isinstance(stage, int) or isinstance(stage, bool) or not 1 <= stage <= 6
            or not isinstance(cur.get("successes"), (list, tuple))):
        return "its curriculum is damaged (it needs a stage from 1 to 6 and a list of episode successes)"
    objects = ckpt["args"].get("num_objects", 3)
    if isinstance(objects, int) and stage > objects:
        return f"its curriculum is damaged (at stage {stage}, beyond its --num-objects {objects})"
    return None


def resume_problem(ckpt: dict) -> Optional[str]:
    """What a checkpoint lacks that --resume needs (optimiser, counters), or None."""
    kinds = {"optimizer": dict, "global_step": int, "update": int, "elapsed": (int, float), "best_score": (list, tuple)}
    for key, kind in kinds.items():
        if not isinstance(ckpt.get(key), kind) or isinstance(ckpt.get(key), bool):
            return f"cannot be resumed: its {key} is missing or damaged"
    opt = ckpt["optimizer"]
    groups = opt.get("param_groups")
    if (not isinstance(opt.get("state"), dict) or not isinstance(groups, list) or len(groups) != 1
            or not isinstance(groups[0], dict) or not isinstance(groups[0].get("params"), list)):
        return "cannot be resumed: its optimizer state is damaged (it needs the state and one group of weights)"
    for i, state in opt["state"].items():
        if not isinstance(state, dict) or (bad := _non_finite(state)) is not None:
            return f"cannot be resumed: its optimizer state holds non-finite values (weight {i}: {bad})"
    if ckpt["global_step"] < 0 or ckpt["update"] < 0 or len(ckpt["best_score"]) != 2:
        return "cannot be resumed: its counters are damaged (negative steps or updates, or no best score)"
    return None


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


def folder_name_problem(name) -> Optional[str]:
    """Why `name` is not one plain folder name (a run name, the first part of one), or None."""
    if not isinstance(name, str) or not name.strip():
        return "is empty; a run name is one plain folder name"
    if name in (".", "..") or "/" in name or (os.sep in name) or (os.altsep and os.altsep in name) or "\0" in name:
        return ("is not one plain folder name: no '/', no '.' or '..' (a run's folder is <--runs-dir>/<run name>, "
                "nothing outside it)")
    if len(name.encode()) > 200:
        return f"is {len(name.encode())} bytes long; use at most 200 (folder names stop at 255, with room for a suffix)"
    return None


def run_dir_for(args) -> Path:
    """The checkpoint's directory when resuming; else runs/<run name>."""
    if args.resume:
        return Path(args.resume).parent
    return Path(args.runs_dir) / (args.run_name or auto_run_name(args))


def _run_of(ckpt: dict) -> Optional[str]:
    """The run name a checkpoint's settings record (None in checkpoints of runs that recorded none)."""
    name = ckpt["args"].get("run_name")
    return Path(name).name if isinstance(name, str) and name else None


def check_run_dir(args) -> None:
    """A run directory belongs to one run: refuse to start a new run in one that holds a run already (a folder holding
    only the events of a start that saved no checkpoint, and is not running, is taken over: open_run_dir), to resume a
    checkpoint in the folder of another run (a resume writes last.pt, final.pt, best.pt and events there), and to
    resume a checkpoint older than the directory's newest (resuming rewrites last.pt and final.pt and drops the
    TensorBoard events after its step)."""
    if args.resume:
        resumed = Path(args.resume)
        ckpt = load_checkpoint(args.resume, "--resume")
        step, owner, folder = ckpt["global_step"], _run_of(ckpt), resumed.resolve().parent
        if owner is not None and owner != folder.name:
            home = Path(str(ckpt["args"].get("runs_dir") or "runs")) / owner
            raise ValueError(f"--resume {args.resume}: this checkpoint is run {owner}'s, and {folder} is not that "
                             f"run's folder (a resume writes its checkpoints and events into the folder it reads "
                             f"from); resume it in a folder of its run's name (e.g. {home / resumed.name}), or start "
                             f"a new run from it with --init-from {args.resume}")
        for newer in (folder / name for name in ("last.pt", "final.pt")):
            if newer.is_file() and newer.resolve() != resumed.resolve():
                theirs, problem = read_checkpoint(str(newer))
                if problem is not None:
                    raise ValueError(f"--resume {args.resume}: {newer} beside it (not the file passed) is broken: "
                                     f"{problem}; resuming would overwrite it, so move it out of {folder} first")
                if _run_of(theirs) != owner:
                    raise ValueError(f"--resume {args.resume}: {newer} beside it is run {_run_of(theirs)}'s, not this "
                                     f"checkpoint's run ({owner}), and resuming would overwrite it; resume it in a "
                                     f"folder of its own, or start a new run from it with --init-from {args.resume}")
                if theirs["global_step"] > step:
                    raise ValueError(f"--resume {args.resume}: {newer} is newer (step {theirs['global_step']:,} "
                                     f"against {step:,}) and resuming would overwrite it; resume {newer}, or copy "
                                     f"{resumed.name} to a folder of its run's name elsewhere and resume it there, or "
                                     f"start a new run from it with --init-from")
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
    held = sorted(p.name for p in run_dir.glob("*.pt"))
    if held:
        resumable = next((run_dir / n for n in ("last.pt", "final.pt", "best.pt") if n in held), None)
        advice = (f"continue it with --resume {resumable}" if resumable is not None else
                  f"start a new run from one of its checkpoints with --init-from {run_dir / held[0]}")
        raise ValueError(f"{run_dir} already holds a run ({', '.join(held[:3])}); choose another --run-name, or "
                         f"{advice}")
    abandoned_events(run_dir)  # refuses a folder whose start may still be running


def _events_writer(path: Path) -> tuple[Optional[str], Optional[int]]:
    """(host, process id) in a TensorBoard events file's name: events.out.tfevents.<time>.<host>.<pid>.<n>."""
    parts = path.name.split(".")
    if len(parts) < 7 or not parts[-2].isdigit():
        return None, None
    return ".".join(parts[4:-2]), int(parts[-2])


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def abandoned_events(run_dir: Path) -> list[Path]:
    """The events files in a folder that holds no checkpoint: a start that died before its first checkpoint left
    them (nothing to resume). A ValueError where the process that writes them may still be running: a start of
    the same name in its first updates (it saves its first checkpoint after --save-interval updates)."""
    events = sorted(run_dir.glob("events.out.tfevents*"))
    import socket  # noqa: PLC0415

    for path in events:
        host, pid = _events_writer(path)
        if host != socket.gethostname() or pid is None or (pid != os.getpid() and _running(pid)):
            who = (f"process {pid}, which is running" if host == socket.gethostname() and pid is not None
                   else f"{host or 'an unknown machine'}, which this machine cannot check")
            raise ValueError(f"{run_dir} holds the events of a start with no checkpoint yet ({path.name}, written by "
                             f"{who}): it may be a run in its first updates; choose another --run-name, or, if that "
                             f"start is over, remove {run_dir}")
    return events


def open_run_dir(args, world: int, global_step: int):
    """runs/<run name>/ (the checkpoint's directory when resuming) and its TensorBoard writer. A new run takes over a
    folder that holds only the events of a start that saved no checkpoint (abandoned_events), removing them."""
    from torch.utils.tensorboard import SummaryWriter

    run_dir = run_dir_for(args)
    run_dir.mkdir(parents=True, exist_ok=True)
    if not args.resume and not any(run_dir.glob("*.pt")):
        stale = abandoned_events(run_dir)
        for path in stale:
            path.unlink()
        if stale:
            print(f"[ppo] {run_dir}: took over the folder of a start that saved no checkpoint (removed its events "
                  f"{', '.join(p.name for p in stale)})", flush=True)
    # purge what a run logged after its checkpoint (the checkpoint's own step stays)
    writer = SummaryWriter(str(run_dir), purge_step=global_step + 1 if args.resume else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" +
                    "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()) + f"\n|world_size|{world}|")
    return run_dir, writer


class StartRecord:
    """What a run's folder held before a start of the trainer, so that a start that fails (an error, a divergence,
    an interrupt) can leave either a resumable run or nothing: discard() removes what this start wrote when the
    folder holds no checkpoint (and the folders it made), and says what is left."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.made = next((p for p in reversed([run_dir, *run_dir.parents]) if not p.exists()), None)  # top new folder
        self.before = set(run_dir.iterdir()) if run_dir.is_dir() else set()

    def newest_checkpoint(self) -> Optional[tuple[Path, int]]:
        """(path, step) of the folder's checkpoint with the most steps that a --resume takes, or None."""
        best = None
        for path in sorted(self.run_dir.glob("*.pt")) if self.run_dir.is_dir() else ():
            ckpt, problem = read_checkpoint(str(path), resume=True)
            if problem is None and (best is None or ckpt["global_step"] > best[1]):
                best = (path, ckpt["global_step"])
        return best

    def discard(self) -> str:
        """Clean up after a failed start; the words that end its error line (where its run stands)."""
        if not self.run_dir.is_dir():
            return "; nothing was written"
        new = [p for p in self.run_dir.iterdir() if p not in self.before]
        for p in new:
            if p.name.endswith(".tmp") and p.is_file():  # a checkpoint cut short by the failure
                p.unlink()
        newest = self.newest_checkpoint()
        if newest is not None:
            return (f"; its newest checkpoint, {newest[0]} (step {newest[1]:,}), is kept: continue with --resume "
                    f"{newest[0]}")
        if any(self.run_dir.glob("*.pt")):
            return f"; {self.run_dir} is left as it was"
        for p in new:
            if p.is_file():
                p.unlink()
        if self.made is not None:
            for folder in [self.run_dir, *self.run_dir.parents]:
                with contextlib.suppress(OSError):
                    folder.rmdir()  # only where empty
                if folder == self.made:
                    break
        return "; no checkpoint had been saved, so nothing of this start is left"


class TrainingDiverged(RuntimeError):
    """An update left the network or its losses non-finite (e.g. too large a learning rate)."""


def check_finite(agent: torch.nn.Module, stats: dict, update: int, step: int) -> None:
    """After an update: raise TrainingDiverged, naming what is not finite, if a loss or a weight or normaliser of
    the agent is NaN or infinite (one reduction over the network; nothing is saved after it)."""
    losses = [k for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "bounds_loss")
              if k in stats and not math.isfinite(stats[k])]
    what = f"the {losses[0]} is {stats[losses[0]]}" if losses else None
    if what is None and (weight := _non_finite(agent.state_dict())) is not None:
        what = f"the network's {weight} is not finite"
    if what is not None:
        raise TrainingDiverged(f"training diverged at update {update} (step {step:,}): {what}; nothing of this update "
                               f"was saved (a smaller --learning-rate may help)")


def fit_problem(module: torch.nn.Module, state: dict) -> Optional[str]:
    """Why `state` (a checkpoint's network) does not load into `module` (the network these settings build), or None."""
    want = module.state_dict()
    missing, extra = [k for k in want if k not in state], [k for k in state if k not in want]
    if missing or extra:
        what = f"lacks {missing[0]}" if missing else f"has {extra[0]}, which this network lacks"
        return f"its network does not fit its settings ({what})"
    for k, v in want.items():
        if tuple(state[k].shape) != tuple(v.shape):
            return (f"its network does not fit its settings ({k} is {list(state[k].shape)}; these settings' network "
                    f"has {list(v.shape)})")
    return None


def optimizer_problem(module: torch.nn.Module, state: dict) -> Optional[str]:
    """Why an Adam state does not fit `module`'s weights (their number, order and shapes), or None."""
    params = list(module.parameters())
    ids = state["param_groups"][0]["params"]
    if len(ids) != len(params):
        return f"its optimizer state is for {len(ids)} weights, and its network has {len(params)}"
    for i, p in zip(ids, params):
        s = state["state"].get(i, {})
        for key in ("exp_avg", "exp_avg_sq"):
            if key in s and (not isinstance(s[key], torch.Tensor) or tuple(s[key].shape) != tuple(p.shape)):
                return f"its optimizer state does not fit its network (weight {i}'s {key})"
    return None


# ----------------------------------------------------------------------------------------------
# Progress: Ctrl-C, timers, the progress line, TensorBoard
# ----------------------------------------------------------------------------------------------
class GracefulStop:
    """First Ctrl-C (or SIGTERM): finish the current update, save last.pt and exit. Second: abort."""

    latest: Optional["GracefulStop"] = None  # the last one made: the command line's exit status reads it

    def __init__(self):
        self.requested, self._old = False, {}
        GracefulStop.latest = self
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
           "ee_to_object": "charts/ee_to_object", "object_lift": "charts/object_lift", "top_speed": "charts/top_speed",
           "policy_loss": "losses/policy_loss",
           "value_loss": "losses/value_loss", "entropy": "losses/entropy", "approx_kl": "losses/approx_kl",
           "clipfrac": "losses/clipfrac", "explained_variance": "losses/explained_variance",
           "bounds_loss": "losses/bounds_loss", "success_restarted": "charts/success_restarted",
           "restarted": "charts/restarted"}


def log_update(writer, record: dict, step: int) -> None:
    for k, v in record.items():
        tag = TB_TAGS.get(k) or (k if k.startswith("reward/") else f"charts/{k}" if k.startswith("success_stage_")
                                 else None)
        if tag is not None and isinstance(v, (int, float)) and math.isfinite(v):
            writer.add_scalar(tag, v, step)


if __name__ == "__main__":
    raise SystemExit("ppo_io.py: error: this file is what the trainer uses around the PPO, not a command of its own; run python "
                     "ppo_stack.py --help")
