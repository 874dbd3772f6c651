"""The command line of ppo_stack.py: `python ppo_stack.py ...` runs main() here. It parses the flags with tyro over
ppo_stack.Args, takes the defaults from --preset or from a checkpoint (--resume, --eval, --init-from: which settings
come from the checkpoint and which a flag may change), checks the machine, and then trains, evaluates
(tools/eval_policy.py) or plots (tools/plot.py). Code that builds Args itself calls ppo_stack.train directly.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_stack as P  # noqa: E402
from ppo_stack import (CHECKPOINT_FLAGS, LAMBDA_FLAGS, PRESETS, RELEASE_VALUES, STAGED_CURRICULA, Args,  # noqa: E402
                       checkpoint_flag, load_checkpoint, policy_export, save_atomic, validate)

# Behaviour of runs made before these fields existed (their checkpoints lack them).
LEGACY_VALUES = dict(heights="resting", current_object="first_pending", clip_observations=None, separate_critic=False)
# What may differ from the checkpoint's settings when a run is resumed or evaluated (the rest is the run's).
# A flagged lambda, or the discount, may change on resume: the return from then on is the new one (README, Learning
# on a CPU); the value normaliser and the critic adapt to it as they do to any change of the return. So may the
# learning rate and its schedule (a change restarts the optimiser's rate at --learning-rate; make_run), and the entropy
# coefficient (a weight of the loss, like the KL target one of the step size), and how the update cuts each rollout
# (minibatches, epochs): no state depends on them. A new success window keeps the last --stage-window recorded episodes.
RESUME_MAY_CHANGE = ("total_timesteps", "save_interval", "torch_threads", "env_threads", "gamma", "learning_rate",
                     "lr_schedule", "kl_threshold", "ent_coef", "num_minibatches", "minibatch_size", "update_epochs",
                     "stage_window", *LAMBDA_FLAGS.values())
# What --init-from must keep: what the network's shape (and its normalisers') depends on.
INIT_MUST_KEEP = ("num_objects", "shapes", "random_orientation", "hidden", "normalize_obs", "normalize_value",
                  "separate_critic")
EVAL_MAY_CHANGE = ("episodes", "eval_stages", "video", "seed", "torch_threads", "env_threads", "backend", "device")


@dataclass
class _Launch:
    """The flags that choose the defaults of all the others."""
    preset: Optional[str] = None
    resume: Optional[str] = None
    eval: Optional[str] = None
    init_from: Optional[str] = None


def launch_flags(argv: list[str]) -> _Launch:
    """--preset (checked; default cpu), --resume, --eval and --init-from from argv, the other flags left alone."""
    known = tyro.cli(_Launch, args=argv, return_unknown_args=True, add_help=False)[0]
    if known.preset is not None and known.preset not in PRESETS:
        raise ValueError(f"--preset {known.preset!r}: must be one of {', '.join(PRESETS)}")
    return known


def parse_args(argv: Optional[list[str]] = None) -> Args:
    """tyro over Args. The defaults come from --preset, or from the checkpoint's Args with --resume, --eval or
    --init-from (so a resumed run keeps its settings unless a flag overrides one, as far as the flag may)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    known = launch_flags(argv)
    given = checkpoint_flag(known)
    checkpoint = getattr(known, given) if given else None
    flag = "--" + given.replace("_", "-") if given else None
    if checkpoint is not None and known.preset is not None:
        raise ValueError(f"--preset cannot be combined with {flag}: the checkpoint's settings are the defaults")
    if checkpoint is not None:
        ckpt = load_checkpoint(checkpoint, flag)
        if known.resume and ckpt.get("policy_only"):
            raise ValueError(f"--resume {checkpoint}: a policy-only export (no optimiser or environment state) "
                             f"can be evaluated with --eval, or trained on with --init-from, not resumed")
        saved = ckpt["args"]
        saved = {k: v for k, v in saved.items() if k in {f.name for f in dataclasses.fields(Args)}}
        # a checkpoint from before a field existed trained with the value that field now names
        saved = {**{k: v for k, v in {**RELEASE_VALUES, **LEGACY_VALUES}.items() if k not in saved}, **saved}
        scales = dict(saved.get("reward_scales") or {})  # older runs set these lambdas through reward_scales
        for term, field in LAMBDA_FLAGS.items():
            if term in scales:
                saved[field] = scales.pop(term)
        saved["reward_scales"] = scales
        saved.update(dict.fromkeys(CHECKPOINT_FLAGS), video=None, eval_stages=None)
        if saved.get("hidden") is not None:
            saved["hidden"] = tuple(saved["hidden"])
        if known.init_from:  # a new run: its own name, length and counters; it starts where the checkpoint stood
            fresh = PRESETS[saved.get("preset", "cpu")]
            saved.update(run_name=None, total_timesteps=fresh.total_timesteps, max_stage=None,
                         start_stage=int(ckpt["curriculum"]["stage"]) if saved.get("curriculum") in STAGED_CURRICULA
                         else None)
            if "stage_window" not in ckpt["args"]:  # the stage rule is the new run's, not part of the policy's world
                saved["stage_window"] = fresh.stage_window
        defaults = Args(**saved)
    else:
        defaults = PRESETS[known.preset or "cpu"]
    args = tyro.cli(Args, default=defaults, args=argv, description=P.__doc__.split("\n\n")[0])
    if checkpoint is not None:
        changeable = {"--resume": RESUME_MAY_CHANGE, "--eval": EVAL_MAY_CHANGE}.get(flag)
        for f in dataclasses.fields(Args):
            new, old = getattr(args, f.name), getattr(defaults, f.name)
            if f.name in CHECKPOINT_FLAGS or new == old:
                continue
            name = f.name.replace("_", "-")
            if changeable is None and f.name in INIT_MUST_KEEP:
                raise ValueError(f"--{name} {new}: --init-from {checkpoint} has a network for --{name} {old}, and "
                                 f"--init-from keeps {', '.join('--' + c.replace('_', '-') for c in INIT_MUST_KEEP)}")
            if changeable is not None and f.name not in changeable:
                raise ValueError(f"--{name} {new}: {flag} {checkpoint} was run with --{name} {old}, and with {flag} "
                                 f"only {', '.join('--' + c.replace('_', '-') for c in changeable)} may be given")
    validate(args)
    return args


def check_machine(args: Args) -> None:
    """What this machine must have for the run (checked by main before any work): a GPU, the Warp extra."""
    if P.resolve_device(args, 0).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {args.device} with --backend {args.backend}: no CUDA GPU is visible to torch "
                         f"(--preset paper needs one); on a CPU use the default preset")
    if args.backend == "warp":
        import importlib.util

        if importlib.util.find_spec("mujoco_warp") is None:
            raise ValueError("--backend warp: mujoco_warp is not installed; pip install -e \".[warp]\"")


def export_policy(checkpoint: str, out: str) -> Path:
    """A policy-only copy of any checkpoint of this trainer (e.g. runs/<run>/last.pt -> checkpoints/<name>.pt)."""
    ckpt = load_checkpoint(checkpoint, "export")
    cur = ckpt["curriculum"]
    window = sum(cur["successes"]) / len(cur["successes"]) if cur.get("successes") else float("nan")
    save_atomic(policy_export(ckpt["args"], ckpt["agent"], int(cur["stage"]), ckpt["global_step"],
                              ckpt.get("elapsed", float("nan")), ckpt.get("success_window", window)), Path(out))
    return Path(out)


def main(argv: Optional[list[str]] = None) -> None:
    try:
        args = parse_args(argv)
        if args.plot is None:
            check_machine(args)  # before any work
        if args.plot is None and args.eval is None:
            P.check_run_dir(args)
        tool = P.load_tool("plot", "--plot") if args.plot else P.load_tool("eval_policy", "--eval") if args.eval else None
    except ValueError as e:
        raise SystemExit(f"ppo_stack.py: error: {e}")
    if args.plot is not None:
        print(f"[ppo] wrote {tool.plot_run(args.plot)}")
    elif args.eval is not None:
        try:
            tool.evaluate(args)
        except KeyboardInterrupt:
            raise SystemExit("ppo_stack.py: evaluation interrupted; nothing was written")
    else:
        P.train(args)
    if P.dist_on():
        P.dist.destroy_process_group()
