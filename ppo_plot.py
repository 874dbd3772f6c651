"""The learning curves of a training run: success per stage and of the curriculum window, the
stage, the end-effector to object distance, the return and the grasp, grip, touching-table and sub-goal terms (and
objects on target, released, let_go and disturb where paid), against environment steps and wall time; stage changes are marked, and so are the settings a resume changed (a run
continued with `--resume ... --box-to-goal-scale 25` has them in its later events). Reads the run's TensorBoard
events (and the trainer's defaults, for a setting that a start by older code did not log).

    python ppo_plot.py runs/<run>             # writes runs/<run>/curves.png
    python ppo_stack.py --plot runs/<run>       # the same, from the trainer's command line
"""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path
from typing import Optional

import numpy as np


# Fields a resume may change (init_from: where a run began, cleared on resume) that do not change what is learned.
BOOKKEEPING = ("resume", "init_from", "total_timesteps", "save_interval", "torch_threads", "env_threads",
               "rollout_torch_threads", "compile_env")


def _first_update(path: Path) -> Optional[tuple[int, dict]]:
    """(step, settings) of an events file's first update; it is written after the start's settings table, so
    reading stops there instead of loading the whole file."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    table = None
    for event in EventFileLoader(str(path)).Load():
        for value in event.summary.value:
            if value.tag == "hyperparameters/text_summary":
                table = value.tensor.string_val[0].decode()
            elif value.tag == "curriculum/stage" and table is not None:
                return event.step, dict(re.findall(r"^\|(\w+)\|(.*)\|$", table, re.M))
    return None


def setting_changes(run_dir: str) -> list[tuple[int, str]]:
    """(first step, "--flag value ...") for each start of the run (one events file each) whose settings differ
    from the start before it, read from the hyperparameters table that every start logs."""
    starts = [start for start in map(_first_update, Path(run_dir).glob("events.out.tfevents*")) if start]
    starts.sort(key=lambda s: s[0])  # by first step: file names order by the second, not by the start
    defaults = trainer_defaults() if len(starts) > 1 else {}
    changes = []
    for (_, before), (step, settings) in zip(starts, starts[1:]):
        if new := changed_settings(before, settings, defaults):
            changes.append((step, " ".join(new)))
    return changes


def changed_settings(before: dict, settings: dict, defaults: dict) -> list[str]:
    """"--flag value" for each setting of a start that differs from the start before it. A field that the start before
    lacked (it ran older code, which had not that setting) counts where it differs from the trainer's default (that
    code behaved as the default does), or, for a field the trainer no longer has, from None or {}."""
    return [f"--{k.replace('_', '-')} {v}" for k, v in settings.items()
            if k not in BOOKKEEPING and before.get(k, defaults.get(k, v if v == "{}" else "None")) != v]


def trainer_defaults() -> dict[str, str]:
    """The trainer's default settings, as the hyperparameters table logs them."""
    import ppo_stack  # here, not at the top: a plot of a single start needs no trainer (nor torch)

    return {f.name: str(getattr(ppo_stack.Args(), f.name)) for f in dataclasses.fields(ppo_stack.Args)}


def switch_marks(steps, switched) -> list[tuple[int, str]]:
    """(step, "--switch") for the first update of a run with --switch's settings in force."""
    return [(int(steps[i]), "--switch") for i in range(len(switched)) if switched[i] and (i == 0 or not switched[i - 1])]


def plot_run(run_dir: str, out: Optional[str] = None) -> Path:
    """The learning curves of a run, against environment steps and wall time: success per
    stage and of the curriculum window, the stage, the end-effector to object distance, the return, the grasp,
    grip and touching-table terms; the stage changes are marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = acc.Tags()["scalars"]
    if "curriculum/stage" not in tags:
        raise ValueError(f"{run_dir}: its events hold no training update (a start that stopped before its first "
                         f"update logs none), so there is nothing to draw")
    series = {t: (np.array([e.step for e in acc.Scalars(t)]), np.array([e.value for e in acc.Scalars(t)]))
              for t in tags}
    steps, stages = series["curriculum/stage"]
    empty = (np.zeros(0), np.zeros(0))
    window = series.get("curriculum/success_window", empty)  # absent where the window was empty (NaN)
    if "charts/elapsed_s" in series:
        clock_steps, minutes = series["charts/elapsed_s"][0], series["charts/elapsed_s"][1] / 60
    else:  # older runs: the events' own clock (exact for a run that was never resumed)
        wall = np.array([e.wall_time for e in acc.Scalars("curriculum/stage")])
        clock_steps, minutes = steps, (wall - wall[0]) / 60
    to_minutes = lambda x: np.interp(x, clock_steps, minutes)  # noqa: E731
    changes = setting_changes(run_dir)
    if "charts/switched" in series:  # where --switch-at was reached within a start
        marked = {step for step, _ in changes}
        changes += [c for c in switch_marks(*series["charts/switched"]) if c[0] not in marked]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    ax = axes[0, 0]
    for t in sorted(t for t in tags if t.startswith("charts/success_stage_")):
        ax.plot(*series[t], lw=0.6, alpha=0.5, label=f"stage {t.rsplit('_', 1)[1]}, per update")
    ax.plot(*window, lw=1.5, color="k", label="window (stage rule)")
    ax.axhline(0.9, color="red", lw=0.8, ls=":")
    ax.set_title("success", fontsize=10)
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    axes[0, 1].step(steps, stages, where="post")
    axes[0, 1].set_title("stage (active objects)", fontsize=10)
    axes[0, 1].set_ylim(0.5, max(3, stages.max()) + 0.5)
    axes[0, 1].set_yticks(range(1, int(max(3, stages.max())) + 1))
    axes[0, 2].plot(*series.get("charts/ee_to_object", ([], [])), lw=1.2)
    axes[0, 2].set_title("end-effector to current object at episode end (m)", fontsize=10)
    axes[1, 0].plot(*series.get("charts/episodic_return", ([], [])), lw=1.2)
    axes[1, 0].set_title("episode return (unscaled)", fontsize=10)
    for t, label in (("reward/grasp", "grasp"), ("reward/grip", "grip"), ("reward/touching_table", "touching table"),
                     ("reward/sub_goal_bonus", "sub-goal bonus"), ("reward/objects_on_target", "objects on target"),
                     ("reward/released", "released"), ("reward/let_go", "let go"), ("reward/disturb", "disturb"),
                     ("reward/arrive", "arrive")):
        if t in series and (t.endswith(("grasp", "grip", "table", "bonus")) or any(series[t][1])):  # the options if paid
            axes[1, 1].plot(*series[t], lw=1.0, label=label)
    axes[1, 1].set_title("reward terms per episode", fontsize=10)
    if axes[1, 1].get_legend_handles_labels()[0]:
        axes[1, 1].legend(fontsize=7)
    ax = axes[1, 2]
    ax.plot(to_minutes(window[0]), window[1], color="k", lw=1.5)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("success (window) against wall time", fontsize=10)
    ax.set_xlabel("wall time (minutes)")
    for ax, to_x in ((axes[0, 0], lambda x: x), (axes[1, 2], to_minutes)):
        for step, label in changes:  # where a resume changed the settings
            ax.axvline(to_x(step), color="tab:purple", ls=":", lw=0.9)
            ax.text(to_x(step), 1.0, " " + label, rotation=90, va="top", ha="right", fontsize=6, color="tab:purple")
    for k, ax in enumerate(axes.flat):
        if k != 5:
            ax.set_xlabel("environment steps")
            for i in range(1, len(stages)):
                if stages[i] != stages[i - 1]:
                    ax.axvline(steps[i], color="grey", ls="--", lw=0.8)
        ax.grid(alpha=0.3)
    if steps.max() > steps.min():
        top = ax.secondary_xaxis("top", functions=(lambda m: np.interp(m, minutes, clock_steps) / 1e6,
                                                   lambda x: to_minutes(x * 1e6)))
        top.set_xlabel("million steps", fontsize=8)
        lo, hi = clock_steps.min() / 1e6, clock_steps.max() / 1e6  # no tick past the run's last step (interp clamps)
        top.set_xticks([t for t in matplotlib.ticker.MaxNLocator(8).tick_values(lo, hi) if lo <= t <= hi])
    else:  # a run of one update: each plot is a point, given a width here rather than by matplotlib's guess
        for k, ax in enumerate(axes.flat):
            x = float(to_minutes(steps[0])) if k == 5 else float(steps[0])
            ax.set_xlim(x - max(1.0, 0.05 * x), x + max(1.0, 0.05 * x))
            for line in ax.get_lines():
                if len(line.get_xdata()) == 1:
                    line.set_marker("o")
    fig.suptitle(Path(run_dir).name, fontsize=10)
    fig.tight_layout()
    path = Path(out) if out else Path(run_dir) / "curves.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


if __name__ == "__main__":  # exit status: 0 written, 1 refused (one line), 130 interrupted
    if sys.argv[1:] in (["-h"], ["--help"]):
        print(__doc__.split("\n\n")[0] + "\n\nusage: python ppo_plot.py RUN_DIR   (writes RUN_DIR/curves.png)")
        raise SystemExit(0)
    if len(sys.argv) != 2 or sys.argv[1].startswith("-"):
        raise SystemExit(f"ppo_plot.py: error: usage: python ppo_plot.py RUN_DIR (a run's folder of TensorBoard events); "
                         f"got {sys.argv[1:]}")
    if not (Path(sys.argv[1]).is_dir() and any(Path(sys.argv[1]).glob("events.out.tfevents*"))):
        raise SystemExit(f"ppo_plot.py: error: {sys.argv[1]}: not a run directory (no TensorBoard events in it)")
    try:
        print(f"wrote {plot_run(sys.argv[1])}")
    except ValueError as e:
        raise SystemExit(f"ppo_plot.py: error: {e}")
    except KeyboardInterrupt:
        print("ppo_plot.py: interrupted", file=sys.stderr)
        raise SystemExit(130)
