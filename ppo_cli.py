"""The command line of ppo_stack.py: `python ppo_stack.py ...` runs main() here. It parses the flags with tyro over
ppo_stack.Args, takes the defaults from --preset or from a checkpoint (--resume, --eval, --init-from: which settings
come from the checkpoint and which a flag may change), checks the settings (validate: ppo_stack.train runs the same
checks on Args built in code) and the machine, and then trains, evaluates (ppo_eval.py) or plots
(ppo_plot.py). Code that builds Args itself calls ppo_stack.train directly. Exit status (EXIT_STATUS, also in
--help): 0 finished, 1 refused or diverged (one line), 2 a flag that cannot be parsed, 130 interrupted.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import inspect
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
import typing
from typing import Annotated, Optional

import torch
import tyro

import ppo_eval
import ppo_plot
import ppo_stack as P
from ppo_stack import (CURRICULA, LAMBDA_FLAGS, PRESETS, RELEASE_VALUES, STAGED_CURRICULA, SWITCHABLE,
                       Args, episode_length_for, first_stage, horizon_for, last_stage)
import ppo_io

# The flags that name a checkpoint; at most one is given.
CHECKPOINT_FLAGS = ("resume", "eval", "init_from")
# Behaviour of runs made before these fields existed (their checkpoints lack them).
LEGACY_VALUES = dict(heights="resting", current_object="first_pending", clip_observations=None, separate_critic=False,
                     switch_at=None, switch={})
# What may differ from the checkpoint's settings when a run is resumed or evaluated (the rest is the run's).
# A flagged lambda, or the discount, may change on resume: the return from then on is the new one
# (docs/cpu_learning.md); the value normaliser and the critic adapt to it as they do to any change of the return. So
# may the learning rate and its schedule (a change restarts the optimiser's rate at --learning-rate; make_run), the
# entropy coefficient (a weight of the loss, like the KL target one of the step size), the switch (a set of those
# changes at a success level), how the update cuts each rollout (minibatches, epochs), and the start states' fractions
# (where the next episodes begin): no state depends on them. A new success window keeps the last --stage-window
# recorded episodes.
# Whether the environment runs compiled changes its results only by float rounding.
RESUME_MAY_CHANGE = ("total_timesteps", "save_interval", "torch_threads", "env_threads", "rollout_torch_threads",
                     "compile_env", "gamma", "learning_rate", "lr_schedule", "kl_threshold", "ent_coef", "switch_at",
                     "switch", "num_minibatches",
                     "minibatch_size", "update_epochs", "stage_window", "start_snapshots", "start_placed",
                     "relax_snapshot_grip", "start_snapshots_of", "start_snapshots_at", "open_snapshot_hand",
                     "start_near_goal", *LAMBDA_FLAGS.values())
# What --init-from must keep: what the network's shape (and its normalisers') depends on.
INIT_MUST_KEEP = ("num_objects", "shapes", "random_orientation", "observe_current", "hidden", "normalize_obs",
                  "normalize_value", "separate_critic")
SEED_MAX = 2**32 - 1  # numpy's np.random.seed takes 0 to 2**32 - 1
INIT_LOGSTD = (-10.0, 5.0)  # the allowed initial log standard deviations
EVAL_MAY_CHANGE = ("episodes", "eval_stages", "eval_rule", "video", "seed", "num_envs", "torch_threads", "env_threads", "backend", "device",
                   "compile_env")


# ----------------------------------------------------------------------------------------------
# The settings' checks: the command line's, and ppo_stack.train's for Args built in code
# ----------------------------------------------------------------------------------------------
def _choices(name: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"--{name} {value!r}: must be one of {', '.join(map(str, allowed))}")


def validate(args: Args) -> None:
    """Raise ValueError naming the bad value and what is allowed. On the command line tyro's Literal types
    refuse bad choices first; the environment's own choices (shapes, distance, ...) are checked by StackEnv."""
    _choices("curriculum", args.curriculum, tuple(CURRICULA))  # the trainer's own choices, for Args built in code
    _choices("lr-schedule", args.lr_schedule, ("fixed", "adaptive"))
    _choices("preset", args.preset, tuple(PRESETS))
    if not 1 <= args.num_objects <= 6:  # before the stage checks below, which depend on it
        raise ValueError(f"--num-objects {args.num_objects}: must be 1 to 6")
    if args.start_stage is not None:
        if args.curriculum not in STAGED_CURRICULA:
            raise ValueError(f"--start-stage {args.start_stage} with --curriculum {args.curriculum}: only the staged "
                             f"curricula ({', '.join(STAGED_CURRICULA)}) have stages; {args.curriculum} trains with "
                             f"all objects active")
        if not 1 <= args.start_stage <= args.num_objects:
            raise ValueError(f"--start-stage {args.start_stage}: must be 1 to --num-objects ({args.num_objects})")
    if args.max_stage is not None:
        if args.curriculum not in STAGED_CURRICULA:
            raise ValueError(f"--max-stage {args.max_stage} with --curriculum {args.curriculum}: only the staged "
                             f"curricula ({', '.join(STAGED_CURRICULA)}) have stages")
        if not first_stage(args) <= args.max_stage <= args.num_objects:
            raise ValueError(f"--max-stage {args.max_stage}: must be from the start stage ({first_stage(args)}) "
                             f"to --num-objects ({args.num_objects})")
    for name in ("num_envs", "horizon", "episode_length", "num_minibatches", "update_epochs", "total_timesteps",
                 "episodes", "save_interval"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    for name in ("horizon_curriculum", "torch_threads", "env_threads", "rollout_torch_threads"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 0")
    unit, positive, nonneg = (lambda v: 0 < v <= 1, "in (0, 1]"), (lambda v: v > 0, "> 0"), (lambda v: v >= 0, ">= 0")
    ranges = {"gamma": unit, "gae_lambda": (lambda v: 0 <= v <= 1, "in [0, 1]"), "learning_rate": positive,
              "clip_coef": positive, "max_grad_norm": positive, "reward_multiplier": positive, "kl_threshold": positive,
              "vf_coef": nonneg, "ent_coef": nonneg, "bounds_loss_coef": nonneg}
    for name, (ok, allowed) in ranges.items():
        value = getattr(args, name)
        if not (math.isfinite(value) and ok(value)):
            raise ValueError(f"--{name.replace('_', '-')} {value}: must be finite and {allowed}")
    for name in LAMBDA_FLAGS.values():
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ValueError(f"--{name.replace('_', '-')} {value}: must be finite and >= 0, or None (the paper's)")
    if args.switch_at is not None and not (math.isfinite(args.switch_at) and 0 < args.switch_at <= 1):
        raise ValueError(f"--switch-at {args.switch_at}: must be a success level in (0, 1], or None (never)")
    if args.switch:
        unknown = sorted(set(args.switch) - set(SWITCHABLE))
        if unknown:
            raise ValueError(f"--switch {unknown[0]}: not a setting it may change; use {', '.join(SWITCHABLE)}")
        if args.switch_at is None:
            raise ValueError(f"--switch {' '.join(f'{k} {v:g}' for k, v in args.switch.items())} needs --switch-at "
                             "(the success level at which it takes effect)")
        try:
            validate(dataclasses.replace(args, **args.switch, switch={}, switch_at=None))
        except ValueError as e:
            raise ValueError(f"--switch: {e}") from None
    if args.clip_observations is not None and not (math.isfinite(args.clip_observations) and args.clip_observations > 0):
        raise ValueError(f"--clip-observations {args.clip_observations}: must be finite and > 0, or None (no clip)")
    if args.observe_slot_rise_max is not None:
        if not (math.isfinite(args.observe_slot_rise_max) and 0 < args.observe_slot_rise_max <= 0.5):
            raise ValueError(f"--observe-slot-rise-max {args.observe_slot_rise_max}: must be a height > 0 and <= 0.5 "
                             "(m), or None (the slot's height read as it is)")
        if args.observe_current != "state":
            raise ValueError(f"--observe-slot-rise-max {args.observe_slot_rise_max} needs --observe-current state (it "
                             "caps a value that option appends)")
    for name, zero in (("start_snapshots", "normal starts only"), ("start_placed", "normal starts only"),
                       ("start_near_goal", "every start drawn normally"),
                       ("review_stages", "every env at the current stage")):
        value = getattr(args, name)
        if not (math.isfinite(value) and 0 <= value < 1):
            raise ValueError(f"--{name.replace('_', '-')} {value}: must be a fraction >= 0 and < 1 (0: {zero})")
    if args.review_stages and args.curriculum not in STAGED_CURRICULA:
        raise ValueError(f"--review-stages {args.review_stages} with --curriculum {args.curriculum}: that curriculum "
                         "has no stages (every object active); use 0, or a staged curriculum")
    if args.start_snapshots_of != "all" and not args.start_snapshots:
        raise ValueError(f"--start-snapshots-of {args.start_snapshots_of} needs --start-snapshots F > 0 (it chooses "
                         "which sub-goal states the restarts draw from)")
    if args.start_snapshots_at != "sub-goal" and not args.start_snapshots:
        raise ValueError(f"--start-snapshots-at {args.start_snapshots_at} needs --start-snapshots F > 0 (it chooses "
                         "the step a start state is taken on)")
    if args.relax_snapshot_grip and not args.start_snapshots:
        raise ValueError("--relax-snapshot-grip needs --start-snapshots F > 0 (it relaxes the restarted states' grip)")
    if not (math.isfinite(args.open_snapshot_hand) and 0 <= args.open_snapshot_hand <= 1):
        raise ValueError(f"--open-snapshot-hand {args.open_snapshot_hand}: must be a fraction from 0 to 1 (0: none)")
    if args.open_snapshot_hand and not args.start_snapshots:
        raise ValueError(f"--open-snapshot-hand {args.open_snapshot_hand} needs --start-snapshots F > 0 (it opens the "
                         "hand of restarted states)")
    if args.start_snapshots + args.start_placed >= 1:
        raise ValueError(f"--start-snapshots {args.start_snapshots} and --start-placed {args.start_placed}: their sum "
                         "must stay below 1 (the rest of the episodes start normally)")
    world = int(os.environ.get("WORLD_SIZE", "1"))  # rank r seeds numpy with seed + r, its envs with seed + 10000 r
    if not 0 <= args.seed <= SEED_MAX - 10_000 * (world - 1):
        raise ValueError(f"--seed {args.seed}: must be >= 0 and <= {SEED_MAX - 10_000 * (world - 1):,} (numpy's seeds "
                         f"stop at 2**32 - 1; rank r adds 10000 r)")
    if not (math.isfinite(args.init_logstd) and INIT_LOGSTD[0] <= args.init_logstd <= INIT_LOGSTD[1]):
        raise ValueError(f"--init-logstd {args.init_logstd}: must be finite, from {INIT_LOGSTD[0]} to {INIT_LOGSTD[1]} "
                         "(a standard deviation of e^-10 to e^5; the actions are in [-1, 1])")
    if args.switch_at is not None and not args.switch:
        raise ValueError(f"--switch-at {args.switch_at} needs --switch (the settings it changes, e.g. --switch "
                         "ent_coef 0); without them it would change nothing")
    if args.resume is None and args.eval is None:  # a new run's folder: <runs-dir>/<run name>
        if not args.runs_dir or "\0" in args.runs_dir:
            raise ValueError(f"--runs-dir {args.runs_dir!r}: must name a folder (default runs)")
        for flag, name in (("--run-name", args.run_name), ("--exp-name", args.exp_name)):
            if (name is not None or flag == "--exp-name") and (problem := ppo_io.folder_name_problem(name)):
                raise ValueError(f"{flag} {name!r}: {problem}")
    if args.stage_window is not None and args.stage_window < 1:
        raise ValueError(f"--stage-window {args.stage_window}: must be >= 1, or None (num_envs episodes)")
    if not 0.0 < args.stage_threshold <= 1.0:
        raise ValueError(f"--stage-threshold {args.stage_threshold}: must be in (0, 1]")
    if args.hidden is not None and (len(args.hidden) == 0 or min(args.hidden) < 1):
        raise ValueError(f"--hidden {args.hidden}: must be one or more positive layer widths")
    for name, field in LAMBDA_FLAGS.items():
        if name in args.reward_scales:
            raise ValueError(f"--reward-scales {name} {args.reward_scales[name]}: set this lambda with "
                             f"--{field.replace('_', '-')}")
    from stack_env import reward_scale_problem  # noqa: PLC0415  (the environment's check, before it is built)
    for name, value in args.reward_scales.items():
        if (problem := reward_scale_problem(name, value)) is not None:
            raise ValueError(f"--reward-scales {name} {value}: {problem}")
    from stack_env import SUB_GOAL_RULES  # noqa: PLC0415  (the environment's table, checked before it is built)
    for name, (allowed, what) in SUB_GOAL_RULES.items():
        value, flag = getattr(args, name), "--" + name.replace("_", "-")
        if value is not None and not allowed(value):
            raise ValueError(f"{flag} {value}: must be {what}, or None (the paper's: no such rule)")
        if value is not None and CURRICULA[args.curriculum]["reward_mode"] == "absolute":
            raise ValueError(f"{flag} {value} with --curriculum absolute: its reward has no sub-goals in order; use a "
                             f"gated curriculum, or leave {flag} out")
    from stack_env import PROGRESS_TERMS, progress_terms_problem  # noqa: PLC0415  (the environment's check)
    if (problem := progress_terms_problem(args.progress_terms)) is not None:
        raise ValueError(f"--progress-terms {' '.join(args.progress_terms)}: {problem}")
    if args.dense_terms == "level" and tuple(args.progress_terms) != PROGRESS_TERMS:
        raise ValueError(f"--progress-terms {' '.join(args.progress_terms)} with --dense-terms level: no term is paid "
                         "as progress; add --dense-terms progress")
    for name in ("let_go_held", "hold_last_sub_goal"):
        if getattr(args, name) and args.sub_goal_speed is None and args.sub_goal_clear is None:
            raise ValueError(f"--{name.replace('_', '-')} needs --sub-goal-speed V or --sub-goal-clear H (without a "
                             "sub-goal rule no sub-goal is held back)")
    from stack_env import GATED_ONLY_TERMS  # noqa: PLC0415  (the environment's list, checked before it is built)
    for name in GATED_ONLY_TERMS:
        if args.reward_scales.get(name) and CURRICULA[args.curriculum]["reward_mode"] == "absolute":
            raise ValueError(f"--reward-scales {name} {args.reward_scales[name]} with --curriculum absolute: its reward "
                             f"has no current object, which {name} is defined by; use a staged curriculum")
    if args.backend == "cpu" and args.device not in ("auto", "cpu"):
        raise ValueError(f"--device {args.device} with --backend cpu: C MuJoCo's environment lives on the CPU; use "
                         "--device cpu (or auto), or --backend warp for a GPU")
    if args.fixed_episode_length and args.horizon_curriculum == 0:
        raise ValueError("--fixed-episode-length needs --horizon-curriculum > 0")
    for stage in range(first_stage(args), last_stage(args) + 1):
        h, e = horizon_for(args, stage), episode_length_for(args, stage)
        if h > e:  # paper, Types of curriculum: "H must be smaller than the episode length"
            what = f"--horizon-curriculum {args.horizon_curriculum} gives H = {h} at stage {stage}" \
                if args.horizon_curriculum else f"--horizon {h}"
            raise ValueError(f"{what}, which exceeds the episode length {e}: the rollout length H must not exceed "
                             f"the episode length; pass --episode-length >= {h} or a smaller horizon")
        if args.minibatch_size is not None and not 1 <= args.minibatch_size <= h * args.num_envs:
            raise ValueError(f"--minibatch-size {args.minibatch_size}: must be from 1 to the rollout of H * num_envs = "
                             f"{h} * {args.num_envs} = {h * args.num_envs} samples (stage {stage})")
        if args.minibatch_size is None and args.num_minibatches > h * args.num_envs:
            raise ValueError(f"--num-minibatches {args.num_minibatches}: must be from 1 to the rollout of H * num_envs "
                             f"= {h} * {args.num_envs} = {h * args.num_envs} samples (stage {stage}); pass a smaller "
                             "--num-minibatches or a --minibatch-size")
    memory_check(args)
    checkpoint_flag(args)
    if args.eval_stages is not None:
        allowed = range(1, args.num_objects + 1) if args.curriculum in STAGED_CURRICULA else [args.num_objects]
        bad = [s for s in args.eval_stages if s not in allowed]
        if args.eval is None or bad or not args.eval_stages:
            raise ValueError(f"--eval-stages {' '.join(map(str, args.eval_stages))}: needs --eval PATH and numbers of "
                             f"active objects from {', '.join(map(str, allowed))} (curriculum {args.curriculum})")
    _choices("eval-rule", args.eval_rule, ("paper", "standing"))
    if args.eval_rule != "paper" and args.eval is None:
        raise ValueError(f"--eval-rule {args.eval_rule} needs --eval PATH (training's rule is --hold-last-sub-goal)")
    if args.eval_rule == "standing" and args.sub_goal_speed is None and args.sub_goal_clear is None:
        raise ValueError(f"--eval-rule standing: {args.eval} trained without a sub-goal rule (--sub-goal-speed, "
                         "--sub-goal-clear), which the standing rule holds the last object to; use --eval-rule paper")
    if args.video is not None and args.eval is None:
        raise ValueError(f"--video {args.video} needs --eval PATH")
    if args.video is not None:
        video = Path(args.video)
        if video.suffix.lower() not in (".mp4", ".gif") or not video.parent.resolve().is_dir():
            raise ValueError(f"--video {args.video}: must end in .mp4 or .gif, in a folder that exists")
        if video.exists():
            raise ValueError(f"--video {args.video}: exists; give a new file name (a run does not overwrite files)")
    if args.plot is not None and not (os.path.isdir(args.plot) and list(Path(args.plot).glob("events.out.tfevents*"))):
        raise ValueError(f"--plot {args.plot}: not a run directory (no TensorBoard events in it)")


from stack_env import ENV_BYTES  # noqa: E402  (the environment's memory, also the demo's check)


def memory_check(args: Args) -> None:
    """Refuse a number of environments this machine's memory cannot hold (CPU backend): each environment, and the
    rollout's H x num_envs samples of (13 K + 50) floats."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # no sysconf here: nothing to compare with
        return
    flag, envs = ("--episodes", args.episodes) if args.eval is not None else ("--num-envs", args.num_envs)
    horizon = 0 if args.eval is not None else max(horizon_for(args, s) for s in range(first_stage(args),
                                                                                        last_stage(args) + 1))
    need = envs * (ENV_BYTES + horizon * (13 * args.num_objects + 50) * 4)
    if args.backend == "cpu" and need > total:
        raise ValueError(f"{flag} {envs:,}: needs about {need / 2**30:,.0f} GiB of memory (about {ENV_BYTES // 1000} "
                         f"kB per environment{', and the rollout of H x num_envs samples' if horizon else ''}); this "
                         f"machine has {total / 2**30:,.0f} GiB")


# The command line's groups (--help shows one box per group); every field of Args is in exactly one.
HELP_GROUPS = {
    "run": ("preset", "exp_name", "run_name", "runs_dir", "seed", "total_timesteps", "save_interval", "resume",
            "init_from"),
    "evaluation": ("eval", "episodes", "eval_stages", "eval_rule", "video", "plot"),
    "environment": ("num_envs", "num_objects", "shapes", "random_orientation", "episode_length", "distance",
                    "start_noise", "joint_penalty", "air_goal_single", "table_threshold", "orientation_ref", "heights",
                    "current_object", "observe_current", "observe_slot_rise_max", "clip_observations"),
    "reward": ("grasp_scale", "touching_table_scale", "grip_scale", "action_penalty_scale", "box_to_goal_scale",
               "goal_achieved_scale", "reward_scales", "reward_multiplier", "dense_terms", "progress_terms",
               "sub_goal_speed", "sub_goal_clear", "let_go_held", "hold_last_sub_goal", "released_rule"),
    "curriculum": ("curriculum", "start_stage", "max_stage", "stage_threshold", "stage_window", "start_placed",
                   "start_snapshots", "start_snapshots_of", "start_snapshots_at", "relax_snapshot_grip",
                   "open_snapshot_hand", "start_near_goal", "review_stages", "switch_at", "switch", "horizon",
                   "horizon_curriculum", "fixed_episode_length"),
    "ppo": ("hidden", "learning_rate", "lr_schedule", "kl_threshold", "num_minibatches", "minibatch_size",
            "update_epochs", "gamma", "gae_lambda", "clip_coef", "clip_vloss", "vf_coef", "ent_coef", "init_logstd",
            "separate_critic", "bounds_loss_coef", "max_grad_norm", "norm_adv", "normalize_obs", "normalize_value"),
    "system": ("backend", "device", "torch_threads", "env_threads", "rollout_torch_threads", "compile_env"),
}


def field_help() -> dict[str, str]:
    """Each Args field's docstring (the string under it in ppo_stack.py), as the help text of its flag."""
    tree = ast.parse(inspect.getsource(Args))
    body = tree.body[0].body
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}


def grouped_type(defaults: Args):
    """A dataclass of one dataclass per help group (each a box of --help), the flags named as Args' fields, with the
    defaults given; parse_args turns the parsed value back into Args (flatten)."""
    hints, docs = typing.get_type_hints(Args), field_help()
    groups = []
    for title, names in HELP_GROUPS.items():
        fields = []
        for name in names:
            value = getattr(defaults, name)
            default = dataclasses.field(default_factory=lambda v=value: copy.deepcopy(v))
            flag = tyro.conf.arg(help=docs.get(name, ""), prefix_name=False)  # --gamma, not --ppo.gamma
            fields.append((name, Annotated[hints[name], flag], default))
        cls = dataclasses.make_dataclass(f"{title}_flags", fields)
        groups.append((title, cls, dataclasses.field(default_factory=cls)))
    return dataclasses.make_dataclass("Flags", groups)


def flatten(flags) -> Args:
    return Args(**{k: v for title in HELP_GROUPS for k, v in dataclasses.asdict(getattr(flags, title)).items()})


def checkpoint_flag(args) -> Optional[str]:
    """The one of --resume/--eval/--init-from that args (Args, or the command line's launch flags) gives, or None; two are refused."""
    given = [n for n in CHECKPOINT_FLAGS if getattr(args, n) is not None]
    if len(given) > 1:
        raise ValueError(f"{' and '.join('--' + n.replace('_', '-') for n in given)} exclude each other: pass one "
                         f"checkpoint")
    return given[0] if given else None


@dataclass
class _Launch:
    """The flags that choose the defaults of all the others."""
    preset: Optional[str] = None
    resume: Optional[str] = None
    eval: Optional[str] = None
    init_from: Optional[str] = None


def launch_flags(argv: list[str], prog: str = "ppo_stack.py") -> _Launch:
    """--preset (checked; default cpu), --resume, --eval and --init-from from argv, the other flags left alone."""
    known = ppo_io.one_line_cli(prog, lambda: tyro.cli(_Launch, args=argv, return_unknown_args=True, add_help=False))[0]
    if known.preset is not None and known.preset not in PRESETS:
        raise ValueError(f"--preset {known.preset!r}: must be one of {', '.join(PRESETS)}")
    return known


def parse_args(argv: Optional[list[str]] = None) -> Args:
    """tyro over Args. The defaults come from --preset, or from the checkpoint's Args with --resume, --eval or
    --init-from (so a resumed run keeps its settings unless a flag overrides one, as far as the flag may)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    used = {a.split("=")[0] for a in argv if a.startswith("-")}
    if "--plot" in used and not used & {"-h", "--help"} and used - {"--plot"}:
        raise ValueError(f"--plot takes no other flags (it only draws a run's curves); drop "
                         f"{', '.join(sorted(used - {'--plot'}))}")
    known = launch_flags(argv)
    given = checkpoint_flag(known)
    checkpoint = getattr(known, given) if given else None
    flag = "--" + given.replace("_", "-") if given else None
    if checkpoint is not None and known.preset is not None:
        raise ValueError(f"--preset cannot be combined with {flag}: the checkpoint's settings are the defaults")
    if checkpoint is not None:
        ckpt = ppo_io.load_checkpoint(checkpoint, flag)  # --resume refuses a policy-only export there
        saved = ckpt["args"]
        if "reward_scale" in saved:  # the 0.01 multiplier's name before it was reward_multiplier
            saved = {**saved, "reward_multiplier": saved["reward_scale"]}
        saved = {k: v for k, v in saved.items() if k in {f.name for f in dataclasses.fields(Args)}}
        # a checkpoint from before a field existed trained with the value that field now names
        saved = {**{k: v for k, v in {**RELEASE_VALUES, **LEGACY_VALUES}.items() if k not in saved}, **saved}
        scales = dict(saved.get("reward_scales") or {})  # older runs set these lambdas through reward_scales
        for term, field in LAMBDA_FLAGS.items():
            if term in scales:
                saved[field] = scales.pop(term)
        saved["reward_scales"] = scales
        saved.update(dict.fromkeys(CHECKPOINT_FLAGS), video=None, eval_stages=None, eval_rule="paper")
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
    # tyro turns a dict field with keys in its default into one flag per key; the command line takes --reward-scales
    # TERM VALUE ... after a checkpoint as without one: the terms it names replace the checkpoint's, the rest stay
    saved_scales = defaults.reward_scales
    flags = ppo_io.one_line_cli("ppo_stack.py", lambda: tyro.cli(
        grouped_type(dataclasses.replace(defaults, reward_scales={})), args=argv,
        description=P.__doc__.split("\n\n")[0] + " " + EXIT_STATUS))
    args = flatten(flags)
    args = dataclasses.replace(args, reward_scales={**saved_scales, **args.reward_scales})
    given_start = any(a.split("=")[0] in ("--start-stage", "--start_stage") for a in argv)
    if known.eval and not any(a.split("=")[0] in ("--num-envs", "--num_envs") for a in argv):
        args = dataclasses.replace(args, num_envs=args.episodes)  # an evaluation runs one environment per episode
        defaults = dataclasses.replace(defaults, num_envs=args.episodes)
    if known.init_from and args.curriculum not in STAGED_CURRICULA and not given_start:
        args = dataclasses.replace(args, start_stage=None)  # the checkpoint's stage means nothing to this curriculum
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
    given_flags(argv, args)
    return args


def _given(argv: list[str], field: str) -> bool:
    """Whether argv sets the Args field `field` (--name, --name=value, or --no-name for a flag)."""
    names = {f"--{field.replace('_', '-')}", f"--{field}", f"--no-{field.replace('_', '-')}", f"--no_{field}"}
    return any(a.split("=")[0] in names for a in argv)


def given_flags(argv: list[str], args: Args) -> None:
    """The flags given on the command line that would change nothing in what runs: refused, not ignored."""
    if args.plot is not None:
        return
    if args.eval is None:
        if _given(argv, "episodes"):
            raise ValueError(f"--episodes {args.episodes} needs --eval PATH (it sets the evaluation's episodes)")
    if _given(argv, "kl_threshold") and args.lr_schedule != "adaptive":
        raise ValueError(f"--kl-threshold {args.kl_threshold} with --lr-schedule {args.lr_schedule}: only the adaptive "
                         "schedule uses a KL target; pass --lr-schedule adaptive, or leave --kl-threshold out")
    if _given(argv, "num_minibatches") and args.minibatch_size is not None:
        raise ValueError(f"--num-minibatches {args.num_minibatches} with --minibatch-size {args.minibatch_size}: the "
                         "minibatch size decides; pass --minibatch-size None to cut the rollout into "
                         "--num-minibatches")


def check_checkpoint(args: Args) -> None:
    """The --resume, --init-from or --eval checkpoint against the network these settings build (and, resumed, its
    optimiser state), before any work: a damaged or hand-made file gets one line naming it and what is wrong."""
    given = checkpoint_flag(args)
    if given is None:
        return
    path, flag = getattr(args, given), "--" + given.replace("_", "-")
    ckpt = ppo_io.load_checkpoint(path, flag)
    shape = dataclasses.replace(args, backend="cpu", device="cpu", compile_env=False, num_envs=1, resume=None,
                                init_from=None, eval=None)
    agent = P.make_agent(args, P.make_env(shape, num_envs=1, seed=0, device="cpu", nthread=1))
    problem = ppo_io.fit_problem(agent, ckpt["agent"])
    if problem is None and given == "resume":
        problem = ppo_io.optimizer_problem(agent, ckpt["optimizer"])
    if problem is not None:
        raise ValueError(f"{flag} {path}: {problem}")


def tool_eval_args(checkpoint: str, argv: list[str], stage: Optional[int] = None) -> Args:
    """The --eval settings of a tool that takes a checkpoint as its positional argument (CHECKPOINT) and passes argv,
    its own flags under the trainer's names (--episodes, --seed): a bad file, or a stage the checkpoint's curriculum
    lacks, is told as CHECKPOINT's, not as the --eval or --eval-stages the user never passed; the network checked."""
    ckpt = ppo_io.load_checkpoint(checkpoint, "CHECKPOINT")
    saved = ckpt["args"]
    curriculum, objects = saved.get("curriculum", "permute"), saved.get("num_objects", 3)
    allowed = range(1, objects + 1) if curriculum in STAGED_CURRICULA else [objects]
    if stage is not None and stage not in allowed:
        raise ValueError(f"CHECKPOINT {checkpoint}: trained with --curriculum {curriculum} and --num-objects "
                         f"{objects}, which has no stage {stage} (this tool looks at stage {stage})")
    try:
        args = parse_args(["--eval", checkpoint, *argv, *(["--eval-stages", str(stage)] if stage else [])])
        check_checkpoint(args)
    except ValueError as e:
        raise ValueError(str(e).replace(f"--eval {checkpoint}", f"CHECKPOINT {checkpoint}")) from None
    return args


def check_machine(args: Args) -> None:
    """What this machine must have for the run (checked by main before any work): a GPU, the Warp extra."""
    if ppo_io.resolve_device(args, 0).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {args.device} with --backend {args.backend}: no CUDA GPU is visible to torch "
                         f"(--preset paper needs one); on a CPU use the default preset")
    if args.backend == "warp":
        import importlib.util

        if importlib.util.find_spec("mujoco_warp") is None:
            raise ValueError("--backend warp: mujoco_warp is not installed; pip install -e \".[warp]\"")


def export_policy(checkpoint: str, out: str) -> Path:
    """A policy-only copy of any checkpoint of this trainer (e.g. runs/<run>/last.pt -> checkpoints/<name>.pt), to a
    new file."""
    if Path(out).exists():
        raise ValueError(f"export to {out}: exists; give a new file name (an export does not overwrite files)")
    ckpt = ppo_io.load_checkpoint(checkpoint, "export")
    cur = ckpt["curriculum"]
    window = sum(cur["successes"]) / len(cur["successes"]) if cur.get("successes") else float("nan")
    ppo_io.save_atomic(ppo_io.policy_export(ckpt["args"], ckpt["agent"], int(cur["stage"]), ckpt["global_step"],
                              ckpt.get("elapsed", float("nan")), ckpt.get("success_window", window)), Path(out))
    return Path(out)


# What a script may rely on (also in --help).
EXIT_STATUS = ("Exit status: 0 finished (or nothing left to do); 1 refused (a bad setting or file, told in one line "
               "before any work) or failed (a diverged run); 2 a flag that cannot be parsed; 130 interrupted (Ctrl-C "
               "or SIGTERM: a run that saved last.pt continues with --resume).")


def _interrupted(left: str) -> None:
    print(f"ppo_stack.py: interrupted{left}", file=sys.stderr, flush=True)
    raise SystemExit(130)


def main(argv: Optional[list[str]] = None) -> None:
    """`python ppo_stack.py ...`: exits as EXIT_STATUS says."""
    try:
        args = parse_args(argv)
        if args.plot is None:
            check_machine(args)  # before any work
        if args.plot is None and args.eval is None:
            if not args.resume and args.run_name is None:  # named now, so that a start that fails knows its folder
                args = dataclasses.replace(args, run_name=ppo_io.auto_run_name(args))
            ppo_io.check_run_dir(args)
        check_checkpoint(args)
        tool = ppo_plot if args.plot else ppo_eval if args.eval else None
    except ValueError as e:
        raise SystemExit(f"ppo_stack.py: error: {e}")
    except KeyboardInterrupt:
        _interrupted("; nothing was written")
    try:
        if args.plot is not None:
            print(f"[ppo] wrote {tool.plot_run(args.plot)}")
        elif args.eval is not None:
            tool.evaluate(args)
    except ValueError as e:
        raise SystemExit(f"ppo_stack.py: error: {'--plot ' if args.plot is not None else ''}{e}")
    except KeyboardInterrupt:
        _interrupted("; nothing was written")
    if args.plot is None and args.eval is None:
        run_training(args)
    if ppo_io.dist_on():
        ppo_io.dist.destroy_process_group()


def run_training(args: Args) -> None:
    """ppo_stack.train for the command line: a start that fails (a refusal inside, a divergence, an interrupt) leaves
    either a resumable run or nothing (ppo_io.StartRecord) and one line; a run stopped by Ctrl-C exits 130."""
    record = ppo_io.StartRecord(ppo_io.run_dir_for(args)) if int(os.environ.get("RANK", "0")) == 0 else None
    left = (lambda: record.discard()) if record is not None else (lambda: "")
    ppo_io.GracefulStop.latest = None
    try:
        P.train(args)
    except (ValueError, ppo_io.TrainingDiverged) as e:
        raise SystemExit(f"ppo_stack.py: error: {e}{left()}") from None
    except KeyboardInterrupt:
        _interrupted(left())
    except BaseException:
        left()
        raise
    stop = ppo_io.GracefulStop.latest
    if stop is not None and stop.requested:  # stopped on request after saving last.pt: not finished
        if ppo_io.dist_on():
            ppo_io.dist.destroy_process_group()
        raise SystemExit(130)


if __name__ == "__main__":
    raise SystemExit("ppo_cli.py: error: this file is the trainer's command line, not a command of its own; run python "
                     "ppo_stack.py --help")
