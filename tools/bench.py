"""Where the trainer's time goes: one warm-up update, then timed updates of the real training loop's pieces
(ppo_stack.make_run, collect_rollout, learn), nothing logged or written.

    python tools/bench.py                         # the CPU preset
    python tools/bench.py --preset paper          # 16384 envs on a GPU (Warp backend)
    python tools/bench.py --num-envs 64 --updates 5
    torchrun --nproc-per-node 2 tools/bench.py    # data parallel

Any ppo_stack.py training flag is accepted; --updates sets the number of timed updates.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_stack as P  # noqa: E402
import ppo_cli  # noqa: E402  (the trainer's, in the repository root)


@dataclasses.dataclass
class Bench(P.Args):
    updates: int = 3
    """timed updates (after one warm-up update)"""


def mlp_flops_per_sample(agent: P.Agent) -> int:
    """Multiply-add FLOPs of the Linear layers per sample and epoch: forward 2*in*out per layer, backward
    4*in*out (input and weight gradients), except no input gradient for the first layer."""
    layers = [m for m in agent.modules() if isinstance(m, nn.Linear)]
    return sum((4 if i == 0 else 6) * m.in_features * m.out_features for i, m in enumerate(layers))


def matmul_gflops(m: int, k: int, n: int, device: torch.device, seconds: float = 0.5) -> float:
    a, w = torch.randn(m, k, device=device), torch.randn(k, n, device=device)
    timer, reps = P.ppo_io.Timer(device), 0
    for _ in range(3):
        a @ w
    with timer("mm"):
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            a @ w
            reps += 1
    return 2.0 * m * k * n * reps / timer.totals["mm"] / 1e9


def bench(args: Bench) -> dict:
    """Returns {"sps", "wall", "steps", "times" (seconds per phase), "update_gflops", "matmul_gflops"}."""
    P.validate(args)
    if args.updates < 1:
        raise ValueError(f"--updates {args.updates}: must be >= 1")
    rank, world, local_rank = P.ppo_io.setup_distributed(args)
    torch.set_num_threads(P.ppo_io.cpu_share(args.torch_threads))
    run = P.make_run(args, P.make_env, rank, world, local_rank)
    device, h = run.obs.device, P.horizon_for(args, run.curriculum.stage)
    timer = P.ppo_io.Timer(device)
    for i in range(1 + args.updates):
        if i == 1:  # the warm-up update (compilation, allocation) is not timed
            timer.totals.clear()
            t0 = time.perf_counter()
        roll = P.collect_rollout(run.agent, run.env, run.obs, h, args, timer)
        run.obs = roll["next_obs"]
        with timer("update"):
            P.learn(run, roll, h, args)
    wall, steps = time.perf_counter() - t0, args.updates * h * args.num_envs
    t = dict(timer.totals)
    t["other"] = max(wall - t.get("env", 0) - t.get("inference", 0) - t.get("update", 0), 0.0)
    width = P.default_hidden(args)[0]
    mb = max(1, P.minibatch_for(args, h) // world)
    update_flops = args.update_epochs * (steps // world) * mlp_flops_per_sample(run.agent)
    out = {"sps": steps / wall, "wall": wall, "steps": steps, "times": t,
           "update_gflops": update_flops / max(t.get("update", 0), 1e-9) / 1e9,
           "matmul_gflops": matmul_gflops(mb, width, width, device)}
    if rank == 0:
        print(f"bench: {args.num_envs} envs x H {h}, {args.updates} timed updates ({steps:,} samples), {world} "
              f"process(es), device {device}, torch threads {torch.get_num_threads()}, network {P.default_hidden(args)}")
        print(f"{'phase':<12}{'seconds':>10}{'share':>9}{'us/sample':>12}")
        for name in ("env", "inference", "update", "other"):
            print(f"{name:<12}{t.get(name, 0):>10.2f}{t.get(name, 0) / wall:>9.1%}{t.get(name, 0) / steps * 1e6 * world:>12.2f}")
        print(f"{'total':<12}{wall:>10.2f}{1:>9.0%}{wall / steps * 1e6 * world:>12.2f}")
        print(f"end-to-end SPS: {out['sps']:,.0f}   env-only SPS: {steps / max(t.get('env', 0), 1e-9):,.0f}")
        print(f"update: {update_flops / 1e9:,.1f} GFLOP ({mlp_flops_per_sample(run.agent) / 1e6:.2f} MFLOP/sample/epoch x "
              f"{args.update_epochs} epochs) in {t.get('update', 0):.2f} s = {out['update_gflops']:.1f} "
              f"GFLOP/s; float32 matmul [{mb}x{width}]@[{width}x{width}]: {out['matmul_gflops']:.1f} GFLOP/s; "
              f"ratio {out['update_gflops'] / out['matmul_gflops']:.2f}")
    return out


def main(argv: list[str] | None = None) -> dict:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        base = P.PRESETS[ppo_cli.launch_flags(argv, "bench.py").preset or "cpu"]
        args = P.ppo_io.one_line_cli("bench.py", lambda: tyro.cli(Bench, default=Bench(**dataclasses.asdict(base)),
                                                                   args=argv, description=__doc__.split("\n\n")[0]))
        P.validate(args)
        ppo_cli.check_machine(args)
        ppo_cli.check_checkpoint(args)  # a --resume or --init-from file that does not fit: one line, before work
        return bench(args)
    except ValueError as e:
        raise SystemExit(f"bench.py: error: {e}")
    except KeyboardInterrupt:
        print("bench.py: interrupted; nothing was written", file=sys.stderr)
        raise SystemExit(130)


if __name__ == "__main__":
    main()
