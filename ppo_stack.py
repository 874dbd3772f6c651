"""PPO for multi-object stacking with a curriculum of active objects (Anca et al., "Achieving Goals
using Reward Shaping and Curriculum Learning").

Read top to bottom, in the style of CleanRL's ppo_continuous_action.py: the settings (Args), the agent, GAE and the
update, the stage curriculum, the rollout and the training loop. Beside it: ppo_io.py (processes, checkpoints, run
directories, progress), ppo_cli.py (the command line and the settings' checks), ppo_eval.py (--eval) and ppo_plot.py
(--plot). The PPO is the
release's (rl_games a2c_continuous, docs/reference.md "PPO"); the curricula are the rows of the paper's Table 3
and the horizon curriculum its Table 4.

    python ppo_stack.py --curriculum permute --horizon 150          # Curriculum 1c, the paper's best
    python ppo_stack.py --preset paper --curriculum permute         # 16384 envs on a GPU (Warp backend)
    torchrun --nproc-per-node 2 ppo_stack.py ...                     # data-parallel over processes
    python ppo_stack.py --resume runs/<run>/last.pt                  # continue exactly where it stopped
    python ppo_stack.py --eval runs/<run>/best.pt --episodes 100 [--video eval.mp4]
    python tools/bench.py                                            # where the time goes
    python ppo_stack.py --plot runs/<run>                            # runs/<run>/curves.png (ppo_plot.py)

Importing this module starts nothing: maze_toy.py reuses Agent, compute_gae and ppo_update.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import random
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from torch.distributions import Categorical, Normal
from torch.nn.parallel import DistributedDataParallel as DDP

import ppo_io  # processes, checkpoints, run directories, progress and TensorBoard (a reader of the PPO can skip it)




@dataclass
class PPOConfig:
    """The update's settings (shared by ppo_stack.train and maze_toy.py). Defaults: the release's rl_games."""
    update_epochs: int = 8
    minibatch_size: int = 3200  # samples per gradient step on this process
    clip_coef: float = 0.2  # surrogate clipping, also the value clipping range (rl_games e_clip)
    vf_coef: float = 4.0
    ent_coef: float = 0.0
    bounds_loss_coef: float = 1e-4
    max_grad_norm: float = 1.0
    clip_vloss: bool = True
    norm_adv: bool = True
    kl_threshold: Optional[float] = None  # adaptive learning rate once per epoch; None: fixed


@dataclass
class Args:
    # --- run -----------------------------------------------------------------------------------
    exp_name: str = "ppo_stack"
    """the name of this experiment (first part of the run name)"""
    run_name: Optional[str] = None
    """run directory name under --runs-dir, one plain folder name (None:
    <exp_name>__<curriculum>__<seed>__<date-time>_<pid>_<n>)"""
    runs_dir: str = "runs"
    """where runs/<run name>/ (TensorBoard events and checkpoints) are written"""
    seed: int = 1
    """seed of the experiment (rank r of a distributed run seeds its environments with seed + 10000 r)"""
    preset: Literal["cpu", "paper", "paper-cpu"] = "cpu"
    """cpu: the defaults shown here (2 CPU cores); paper: the release's configuration exactly (16384 envs, minibatch
    32768, the Warp backend on a GPU, its reward, discount and PPO); paper-cpu: the release's reward, discount, PPO,
    stage rule and network at this CPU scale (256 envs)"""
    total_timesteps: int = 50_000_000
    """total environment steps over all environments and ranks"""
    torch_threads: int = 0
    """torch CPU threads per process (0: the machine's cores divided by the processes on this node)"""
    save_interval: int = 20
    """write runs/<run>/last.pt every this many updates (also best.pt on improvement, final.pt at the end)"""
    resume: Optional[str] = None
    """continue from this checkpoint: model, optimiser, normalisers, curriculum, counters, RNG, envs"""
    init_from: Optional[str] = None
    """a new run from this checkpoint's (or policy export's) weights, normalisers, stage and settings (any flag may
    change but the network's shape); a fresh optimiser at --learning-rate, an empty window, steps from 0"""
    # --- evaluation and plots ------------------------------------------------------------------
    eval: Optional[str] = None
    """evaluate this checkpoint (deterministic actions) instead of training"""
    episodes: int = 100
    """episodes per number of active objects in --eval"""
    eval_stages: Optional[tuple[int, ...]] = None
    """with --eval: the numbers of active objects to evaluate (None: every one, 1 to --num-objects)"""
    eval_rule: Literal["paper", "standing"] = "paper"
    """with --eval: when an episode succeeds; paper (the step every active object is within 3 cm of its slot, also one
    carried through it) or standing (beyond the paper: training's --hold-last-sub-goal rule, for a checkpoint with a
    sub-goal rule: the tower's last object also set down, let go and the hand lifted clear; a stage-1 goal in the air
    keeps the paper's rule)"""
    video: Optional[str] = None
    """with --eval: an mp4 or GIF (front camera, 2 x 2 envs) of one episode per number of active objects"""
    plot: Optional[str] = None
    """write <this run dir>/curves.png (success, stage, distance, return, reward terms; steps and wall time)"""
    # --- environment (stack_env.StackEnv) ------------------------------------------------------
    num_envs: int = 256
    """parallel environments in total (split evenly over ranks); 256 keeps 2 CPU cores busy with physics"""
    num_objects: int = 3
    """objects in the scene, 1 to 6 (the paper uses 3); the last stage has all of them active"""
    shapes: Literal["cubes", "tetrominoes"] = "cubes"
    """object shapes (paper, Increasing complexity: L, T and I tetrominoes)"""
    random_orientation: bool = False
    """random initial yaw of the objects, with the hand quaternion in the observation (paper, RandOr row)"""
    grasp_scale: Optional[float] = 5.0
    """lambda of the grasp term; CPU preset 5 (None: the paper's, 0 for cubes and 2 for tetrominoes)"""
    touching_table_scale: Optional[float] = 1.0
    """lambda of the touching-table penalty; CPU preset 1 (None: the paper's 5)"""
    grip_scale: Optional[float] = 5.0
    """lambda of the grip term (pads closed on the current object; not the paper's); CPU preset 5 (None: 0)"""
    action_penalty_scale: Optional[float] = None
    """lambda of the penalty on the actions and the joints' distance from the start (None: the paper's 0.01)"""
    box_to_goal_scale: Optional[float] = None
    """lambda of the current object's distance to its goal (None: the paper's 5)"""
    goal_achieved_scale: Optional[float] = None
    """lambda of the goal-achieved term, paid on the step that ends the episode in success (None: the paper's 150)"""
    reward_scales: dict[str, float] = dataclasses.field(default_factory=dict)
    """other reward lambdas by term name, e.g. --reward-scales ee_to_box 10 released 5 (a term not named keeps the
    paper's, or after --init-from, --resume or --eval the checkpoint's)"""
    dense_terms: Literal["level", "progress"] = "level"
    """beyond the paper: level (the paper's: the distance, grasp, grip and let_go terms paid at their value every step)
    or progress (potential-based shaping: gamma * value(s') - value(s), so that the switch of the current object at a
    sub-goal costs its drop once, not every step after it)"""
    progress_terms: tuple[str, ...] = ("box_to_goal", "ee_to_box", "grasp", "grip", "let_go")  # stack_env's default
    """beyond the paper, with --dense-terms progress: the terms paid as progress; adding objects_on_target and released
    pays the placed and let-go objects once, when they come, instead of every step they stay, so that no stream pays
    for holding (default: the distance, grasp, grip and let_go terms)"""
    sub_goal_speed: Optional[float] = None
    """beyond the paper: a sub-goal (its bonus, and the switch to the next object) counts only once the object rests in
    its slot moving at most this fast (m/s); the sub-goals of the step that completes the tower count as before;
    success is unchanged (None: at any speed, the paper's)"""
    sub_goal_clear: Optional[float] = None
    """beyond the paper: a sub-goal (its bonus, and the switch to the next object) counts only once the finger midpoint
    stands this far (m) above the placed object's centre, i.e. the hand has let it go and lifted clear of it (0.09:
    the pads' lower edge, 5.4 cm below it, 6 mm over a cube's top); the sub-goals of the step that completes the tower count as
    before; success is unchanged (None: at any height, the paper's)"""
    let_go_held: bool = False
    """beyond the paper, with --sub-goal-speed or --sub-goal-clear: the let_go term also pays while the current object
    rests in its slot with its sub-goal held back by the rule, so that opening the hand on a placed cube pays before
    the lift that counts it (off: let_go pays only after a sub-goal has counted)"""
    hold_last_sub_goal: bool = False
    """beyond the paper, training only, with --sub-goal-speed or --sub-goal-clear: the step that completes the tower
    ends the episode only once the last object's sub-goal passes the same rule (set down, the hand let go and lifted
    clear), so that the release of the tower's last object, which stage S + 1 needs, is practised at stage S; the stage
    window and the logged success count by this stricter rule, while --eval and the tools count by the paper's; a
    stage-1 goal in the air, where nothing can be let go, keeps the paper's rule (off: the step that completes the
    tower ends the episode, the paper's)"""
    released_rule: Literal["release", "above"] = "release"
    """which placed objects the released term counts as let go: release (the release's test: the grasp point more than
    0.03 m from the object on every axis) or above (beyond the paper: also those with the finger midpoint 0.09 m over
    their centre, which the pads cannot hold: the tower's lower cube while the next one is carried onto it)"""
    distance: Literal["l1", "l2sq"] = "l1"
    """distance in the dense terms: l1 (the release) or l2sq (the paper's text)"""
    start_noise: Literal["release", "paper"] = "release"
    """robot start noise: the release's +-0.125 rad, or the paper's 8 % of the joint range"""
    joint_penalty: Literal["midrange", "initial"] = "midrange"
    """the action penalty's joint term: distance from each joint range's midpoint (the release), or from the
    episode's start pose (the paper's text)"""
    air_goal_single: bool = True
    """with one active object its goal may be in the air (the release); --no-air-goal-single: on the table"""
    table_threshold: Literal["release", "paper"] = "release"
    """the touching-table term pays when the finger midpoint is within 0.08 m of the table top (the release), or at
    the table's height (the paper's text: the midpoint, 5.5 cm above the pads' lower edge, never gets there)"""
    orientation_ref: Literal["down", "initial"] = "down"
    """the orientation term: the hand against pointing down (the release), or against its orientation at the
    episode's start pose (the paper's text)"""
    heights: Literal["release", "resting"] = "release"
    """goal and spawn heights: the release's z = 0.193, or centred on a resting object"""
    current_object: Literal["release", "first_pending"] = "release"
    """current object: the number of sub-goals achieved (the release), or the first active one not yet placed"""
    observe_current: Literal["index", "state"] = "index"
    """beyond the paper: "state" appends the current object's position, orientation and velocities, its offset from
    the hand and its tower slot's offset from it to the observation (the release's names it by an index only)"""
    observe_slot_rise_max: Optional[float] = None
    """beyond the paper, with --observe-current state: for the objects placed on another (tower positions 2 and up)
    the appended height of the slot over the object is read at most this (m); at 0.065, about one cube (a second
    cube's slot stands 6-7 cm over it), a third cube's slot (12-13 cm over it) reads as a second's until it is lifted"""
    clip_observations: Optional[float] = 5.0
    """clip the raw observation to +-this before normalising (the release's clipObservations 5; None: no clip)"""
    backend: Literal["cpu", "warp"] = "cpu"
    """physics backend: C MuJoCo on the CPU, or MuJoCo Warp on a GPU"""
    device: str = "auto"
    """torch device for the env and the network (auto: cpu for backend cpu, cuda:<local rank> for warp)"""
    env_threads: int = 0
    """physics threads per process (0: the machine's cores divided by the processes on this node)"""
    rollout_torch_threads: int = 1
    """torch threads while a rollout is collected (0: as --torch-threads); more would spin while MuJoCo steps"""
    compile_env: bool = False
    """the environment's per-step torch work through torch.compile (fused ops, 1.07-1.20x end to end; ~30 s to compile)"""
    # --- curricula (paper Table 3 rows and Table 4) --------------------------------------------
    curriculum: Literal["absolute", "fixed", "padded", "staggered", "permute"] = "permute"
    """the paper's Table 3 rows: absolute; padded (1a, inactive objects zeroed); fixed (1b, fixed order); staggered (all
    objects active, rewarded one at a time); permute (1c, a new order each episode, the best)"""
    start_stage: Optional[int] = None
    """first stage S (active objects) of the staged curricula (None: 1); absolute and staggered use all"""
    max_stage: Optional[int] = None
    """last stage of the staged curricula (None: --num-objects; Table 4 trains up to 2 active objects)"""
    stage_threshold: float = 0.9
    """advance S when the success over the last --stage-window episodes of stage S reaches this (paper: 90 %)"""
    stage_window: Optional[int] = 2048
    """episodes in the stage's success window; CPU preset 2048 (None: num_envs, the release's rule, which a 256-env
    run can cross by chance)"""
    switch_at: Optional[float] = None
    """once a full success window of the first stage reaches this (or the curriculum has moved on), the run goes on
    with --switch's settings, as a --resume with them would (checkpoints keep whether it has); None: never"""
    switch: dict[str, float] = dataclasses.field(default_factory=dict)
    """the settings from --switch-at on, by field name: ent_coef, gamma and the lambda flags' fields, e.g.
    --switch ent_coef 0 goal_achieved_scale 1000"""
    start_snapshots: float = 0.0
    """beyond the paper: at stage >= 2, this fraction of the episodes starts from a state an earlier episode reached on
    the step it achieved a sub-goal (its bonus counted as collected); the stage window and the logged success count
    only the episodes that began normally (0: every episode begins normally, the paper's)"""
    start_snapshots_of: Literal["all", "failed"] = "all"
    """with --start-snapshots: all: every sub-goal state is stored as it is reached; failed: a sub-goal state is stored
    only once its episode has ended without success, so that the restarts practise the states the policy goes on to
    fail from (a restart's own start state is not stored again)"""
    start_snapshots_at: Literal["sub-goal", "placed"] = "sub-goal"
    """with --start-snapshots: sub-goal: a state is taken on the step a sub-goal counts; placed: on the step an object
    first rests in its slot in the episode, whether or not its sub-goal counts then (with --sub-goal-clear it counts
    only once the hand has let go and lifted), so that the release itself can be practised from there"""
    relax_snapshot_grip: bool = False
    """with --start-snapshots: a restarted state's finger targets are set to the fingers' positions (the squeeze of
    a pinch relaxed, the physical state unchanged), so that opening the hand is one step away"""
    open_snapshot_hand: float = 0.0
    """with --start-snapshots: this fraction of the restarted states begins with the hand let go (the fingers and
    their targets fully open, the arm where it was), so that the next pick is practised from where a release leaves
    the hand (0: none)"""
    start_placed: float = 0.0
    """beyond the paper: at stage S >= 2, this fraction of the episodes begins with the first 1 to S - 1 objects of the
    order resting in their tower slots (their bonus counted as collected), the hand at its start pose, the other objects
    on cells at least 9 cm from the goal; counted apart as --start-snapshots' are"""
    start_near_goal: float = 0.0
    """beyond the paper: at stage S >= 2, this fraction of the normally drawn episodes puts the second object of the
    order on a cell within 20 cm (xy) of the goal, where the tower is most often knocked or the pick missed; counted
    apart as --start-snapshots' are (an evaluation draws every start normally)"""
    review_stages: float = 0.0
    """beyond the paper: at stage S >= 2, this fraction of the envs runs episodes of the stages before it (1 to S - 1,
    an equal share each), so that what they taught stays trained; the window counts stage S only, and each stage's
    success is logged apart (0: every env at stage S, the paper's)"""
    horizon: int = 150
    """horizon length H: rollout steps per env per update (paper Table A2: 150)"""
    episode_length: int = 150
    """maximum episode length in steps (must be >= H)"""
    horizon_curriculum: int = 0
    """second curriculum (paper, Horizon length): if > 0, H = this * S and the episode length with it"""
    fixed_episode_length: bool = False
    """with --horizon-curriculum: keep --episode-length fixed and scale only H (Table 4, row 100 / 50-100)"""
    # --- PPO (docs/reference.md "PPO": the release's rl_games configuration) ------------------------
    hidden: Optional[tuple[int, ...]] = (256, 128, 64)
    """MLP widths; CPU preset 256 128 64 (None: the paper's 256 256 256, one more 256 layer for tetrominoes)"""
    learning_rate: float = 5e-4
    """Adam learning rate (paper Table A2)"""
    lr_schedule: Literal["fixed", "adaptive"] = "adaptive"
    """adaptive: rl_games' KL schedule (x/÷ 1.5 per epoch; CPU preset); fixed: the release's (paper Table A2)"""
    kl_threshold: float = 0.016
    """KL target of the adaptive schedule; CPU preset 0.016 (the release's rl_games file: 0.008, paper Table A2)"""
    num_minibatches: int = 12
    """minibatches per epoch: the rollout of H * num_envs samples is cut into near-equal minibatches of
    ceil(H * num_envs / this) samples, this many where it divides the rollout (256 x 150 / 12 = 3200)"""
    minibatch_size: Optional[int] = None
    """samples per gradient step over all ranks, instead of --num-minibatches (near-equal minibatches)"""
    update_epochs: int = 4
    """mini-epochs over each rollout; CPU preset 4 (the release: 8, its rl_games file's mini_epochs)"""
    gamma: float = 0.95
    """discount factor; CPU preset 0.95 (the release: 0.99, paper Table A2)"""
    gae_lambda: float = 0.95
    """GAE lambda (paper Table A2: GAE tau)"""
    reward_multiplier: float = 0.01
    """the environment's summed reward is multiplied by this before GAE (rl_games' reward_shaper scale_value); not a
    lambda: the lambdas weight the terms inside the environment (the reward group)"""
    clip_coef: float = PPOConfig.clip_coef
    """surrogate clipping, also the value clipping range (rl_games e_clip)"""
    clip_vloss: bool = PPOConfig.clip_vloss
    """clipped value loss (rl_games clip_value)"""
    vf_coef: float = PPOConfig.vf_coef
    """critic coefficient (rl_games critic_coef)"""
    ent_coef: float = 0.005
    """entropy coefficient; CPU preset 0.005 (the release: 0, paper Table A2)"""
    init_logstd: float = 0.0
    """initial log standard deviation of the Gaussian policy (the release: 0, i.e. std 1); with --init-from, a
    value other than the policy's own run's replaces its learned log-std in every action dimension"""
    separate_critic: bool = False
    """the critic on a trunk of its own (rl_games separate=True); the release shares one trunk"""
    bounds_loss_coef: float = PPOConfig.bounds_loss_coef
    """penalty on action means outside [-1.1, 1.1] (rl_games bounds_loss_coef)"""
    max_grad_norm: float = PPOConfig.max_grad_norm
    """gradient-norm clip"""
    norm_adv: bool = PPOConfig.norm_adv
    """normalise advantages over the whole rollout (all ranks)"""
    normalize_obs: bool = True
    """running mean/std input normalisation (saved in checkpoints)"""
    normalize_value: bool = True
    """running mean/std value normalisation (saved in checkpoints)"""


# The options by which a training episode may begin other than normally (each a fraction; counted apart from the
# window and the logged success); an evaluation sets every one to 0.
START_STATE_OPTIONS = ("start_snapshots", "start_placed", "start_near_goal")


# Where the CPU preset (the Args defaults) departs from the release's configuration; each departure was
# measured at CPU scale (README, "CPU preset vs the paper"; docs/training.md). The paper preset puts the release's values back.
RELEASE_VALUES = dict(gamma=0.99, grasp_scale=None, touching_table_scale=None, grip_scale=None,  # None: the paper's
                      lr_schedule="fixed", kl_threshold=0.008, update_epochs=8, stage_window=None, hidden=None,
                      ent_coef=0.0)


# The reward lambdas that have flags of their own (the rest go through --reward-scales): term -> Args field.
LAMBDA_FLAGS = {"grasp": "grasp_scale", "touching_table": "touching_table_scale", "grip": "grip_scale",
                "action_penalty": "action_penalty_scale", "box_to_goal": "box_to_goal_scale",
                "goal_achieved": "goal_achieved_scale"}


# One source of truth for defaults: a preset is the Args above with a few fields replaced.
PRESETS: dict[str, Args] = {
    "cpu": Args(),
    # Paper scale (Table A2): 16384 envs, minibatch 32768, on a GPU physics backend, the release's PPO.
    "paper": dataclasses.replace(Args(), preset="paper", num_envs=16384, minibatch_size=32768,
                                 backend="warp", total_timesteps=30_000_000_000, **RELEASE_VALUES),
    # The release's settings at CPU scale: the CPU preset's environments and minibatches, the rest the release's.
    "paper-cpu": dataclasses.replace(Args(), preset="paper-cpu", **RELEASE_VALUES),
}


# Paper Table 3 rows -> StackEnv keyword arguments (docs/interface.md).
CURRICULA: dict[str, dict] = {
    "absolute": dict(reward_mode="absolute", stop_on="all", pad_inactive=False, order="fixed"),
    "padded": dict(reward_mode="gated", stop_on="active", pad_inactive=True, order="fixed"),  # 1a
    "fixed": dict(reward_mode="gated", stop_on="active", pad_inactive=False, order="fixed"),  # 1b
    "staggered": dict(reward_mode="gated", stop_on="all", pad_inactive=False, order="fixed"),
    "permute": dict(reward_mode="gated", stop_on="active", pad_inactive=False, order="permute"),  # 1c
}


# The baselines absolute and staggered have no stage curriculum: every object is active from the start.
STAGED_CURRICULA = ("padded", "fixed", "permute")


# === The agent: shared MLP trunk (ELU), Gaussian head with state-independent log-std, running normalisers ===========
class RunningMeanStd(nn.Module):
    """Running mean and variance of a stream of batches (parallel-variance update), reduced over ranks."""

    def __init__(self, shape: tuple[int, ...], epsilon: float = 1e-5, clip: Optional[float] = 5.0):
        super().__init__()
        self.epsilon, self.clip = epsilon, clip
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        k = self.mean.numel()
        x = x.reshape(-1, k).double()
        stats = torch.cat([x.new_tensor([x.shape[0]]), x.sum(0), (x * x).sum(0)])
        ppo_io.all_reduce_(stats)
        n = stats[0]
        mean = (stats[1: 1 + k] / n).view_as(self.mean)
        var = (stats[1 + k:] / n).view_as(self.mean) - mean * mean
        delta, total = mean - self.mean, self.count + n
        m2 = self.var * self.count + var.clamp_min(0.0) * n + delta * delta * self.count * n / total
        self.mean += delta * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.mean.float()) / torch.sqrt(self.var.float() + self.epsilon)
        return y if self.clip is None else y.clamp(-self.clip, self.clip)

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * torch.sqrt(self.var.float() + self.epsilon) + self.mean.float()


class Agent(nn.Module):
    """Actor-critic with a shared trunk (rl_games' separate=False). The critic outputs a normalised value;
    get_value and get_action_and_value return it denormalised. Normalisers are submodules (in state_dict)."""

    def __init__(self, obs_dim: int, action_space: gym.spaces.Space, hidden=(256, 256, 256),
                 normalize_obs: bool = True, normalize_value: bool = True, init_logstd: float = 0.0,
                 separate_critic: bool = False):
        super().__init__()

        def mlp() -> nn.Sequential:
            layers, width = [], obs_dim
            for h in hidden:
                layers += [nn.Linear(width, h), nn.ELU()]
                width = h
            return nn.Sequential(*layers)

        width = hidden[-1] if hidden else obs_dim
        self.trunk = mlp()
        self.critic_trunk = mlp() if separate_critic else None  # rl_games' separate=True
        self.critic = nn.Linear(width, 1)
        self.continuous = isinstance(action_space, gym.spaces.Box)
        if self.continuous:
            act_dim = int(np.prod(action_space.shape))
            self.actor_mean = nn.Linear(width, act_dim)
            self.actor_logstd = nn.Parameter(torch.full((act_dim,), float(init_logstd)))  # release: 0
        elif isinstance(action_space, gym.spaces.Discrete):
            self.actor_logits = nn.Linear(width, int(action_space.n))
        else:
            raise ValueError(f"action space {action_space}: must be gymnasium Box or Discrete")
        for m in self.modules():  # rl_games 'default' initialiser: torch's weights, zero biases
            if isinstance(m, nn.Linear):
                nn.init.zeros_(m.bias)
        self.obs_rms = RunningMeanStd((obs_dim,)) if normalize_obs else None
        self.value_rms = RunningMeanStd((), clip=None) if normalize_value else None

    def _features(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(actor features, critic features): the same tensor for the shared trunk."""
        x = self.obs_rms.normalize(obs) if self.obs_rms is not None else obs
        z = self.trunk(x)
        return z, (self.critic_trunk(x) if self.critic_trunk is not None else z)

    def _dist(self, z: torch.Tensor):
        if self.continuous:
            mu = self.actor_mean(z)
            return Normal(mu, self.actor_logstd.exp().expand_as(mu), validate_args=False), mu
        return Categorical(logits=self.actor_logits(z), validate_args=False), None

    def _logprob_entropy(self, d, action):
        if self.continuous:
            return d.log_prob(action).sum(-1), d.entropy().sum(-1)
        return d.log_prob(action.long()), d.entropy()

    def denormalize_value(self, v: torch.Tensor) -> torch.Tensor:
        return self.value_rms.denormalize(v) if self.value_rms is not None else v

    def normalize_value(self, v: torch.Tensor) -> torch.Tensor:
        return self.value_rms.normalize(v) if self.value_rms is not None else v

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.denormalize_value(self.critic(self._features(obs)[1]).squeeze(-1))

    def get_action_and_value(self, obs: torch.Tensor, action: Optional[torch.Tensor] = None,
                             deterministic: bool = False):
        z, zc = self._features(obs)
        d, mu = self._dist(z)
        if action is None:
            if deterministic:
                action = mu if self.continuous else d.logits.argmax(-1)
            else:
                action = d.sample()
        logprob, entropy = self._logprob_entropy(d, action)
        return action, logprob, entropy, self.denormalize_value(self.critic(zc).squeeze(-1))

    def forward(self, obs: torch.Tensor, action: torch.Tensor):
        """For the update: (logprob, entropy, normalised value, action mean or None)."""
        z, zc = self._features(obs)
        d, mu = self._dist(z)
        logprob, entropy = self._logprob_entropy(d, action)
        return logprob, entropy, self.critic(zc).squeeze(-1), mu


# === GAE and the PPO update (the project's only PPO update; maze_toy.py uses it with a Discrete head) ===============
def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
                gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE over [T, N]. dones[t]: the episode ended at step t, so V of the next row (a new episode after the
    env's same-step autoreset) is not bootstrapped. Time-limit bootstrapping is the caller's: it adds
    gamma * V(final_obs) to rewards at truncated steps."""
    nonterminal = 1.0 - dones.float()
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(rewards.shape[0])):
        next_v = next_value if t == rewards.shape[0] - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_v * nonterminal[t] - values[t]
        last = delta + gamma * gae_lambda * nonterminal[t] * last
        advantages[t] = last
    return advantages, advantages + values


def _global_mean_std(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    s = ppo_io.all_reduce_(torch.stack([x.new_tensor(float(x.numel())), x.sum(), (x * x).sum()]).double())
    mean = s[1] / s[0]
    std = torch.sqrt((s[2] / s[0] - mean * mean).clamp_min(0.0) * s[0] / (s[0] - 1).clamp_min(1.0))
    return mean.float(), std.float()


def bounds_loss(mu: Optional[torch.Tensor], soft_bound: float = 1.1) -> torch.Tensor:
    """rl_games' penalty on action means outside [-1.1, 1.1] (the env clips actions to [-1, 1])."""
    if mu is None:
        return torch.zeros(())
    return ((mu - soft_bound).clamp_min(0.0) ** 2 + (mu + soft_bound).clamp_max(0.0) ** 2).sum(-1).mean()


def adapt_learning_rate(optimizer: torch.optim.Optimizer, kl: float, kl_threshold: float) -> None:
    """rl_games' AdaptiveScheduler: lr / 1.5 when KL > 2 * threshold, lr * 1.5 when KL < threshold / 2."""
    for group in optimizer.param_groups:
        if kl > 2.0 * kl_threshold:
            group["lr"] = max(group["lr"] / 1.5, 1e-6)
        elif kl < 0.5 * kl_threshold:
            group["lr"] = min(group["lr"] * 1.5, 1e-2)


def ppo_update(model: nn.Module, optimizer: torch.optim.Optimizer, batch: dict[str, torch.Tensor],
               cfg: PPOConfig) -> dict[str, float]:
    """update_epochs passes over this process's flat batch in round(n / minibatch_size) near-equal minibatches.
    `model` is the Agent, or its DistributedDataParallel wrapper (which averages the gradients over ranks).
    Advantages are normalised over the whole batch (all ranks). The value normaliser is updated with the
    returns first (the value loss is in normalised units); the observation normaliser with the observations
    last, so that the rollout's log-probs and the first epoch see the same normalisation."""
    agent: Agent = getattr(model, "module", model)
    obs, actions, old_logprobs = batch["obs"], batch["actions"], batch["logprobs"]
    advantages, returns, old_values = batch["advantages"], batch["returns"], batch["values"]
    n = obs.shape[0]
    if cfg.norm_adv:
        mean, std = _global_mean_std(advantages)
        advantages = (advantages - mean) / (std + 1e-8)
    if agent.value_rms is not None:
        agent.value_rms.update(returns)
    old_v, ret = agent.normalize_value(old_values), agent.normalize_value(returns)
    num_minibatches = max(1, round(n / cfg.minibatch_size))
    sums = collections.defaultdict(float)
    for _ in range(cfg.update_epochs):
        epoch_kl = torch.zeros((), device=obs.device)
        for mb in torch.randperm(n, device=obs.device).tensor_split(num_minibatches):
            logprob, entropy, v, mu = model(obs[mb], actions[mb])
            logratio = logprob - old_logprobs[mb]
            ratio = logratio.exp()
            adv = advantages[mb]
            pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
            v_err = (v - ret[mb]) ** 2
            if cfg.clip_vloss:
                v_clipped = old_v[mb] + (v - old_v[mb]).clamp(-cfg.clip_coef, cfg.clip_coef)
                v_err = torch.max(v_err, (v_clipped - ret[mb]) ** 2)
            v_loss = 0.5 * v_err.mean()
            b_loss = bounds_loss(mu).to(v_loss.device)
            loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy.mean() + cfg.bounds_loss_coef * b_loss
            optimizer.zero_grad(set_to_none=False)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                approx_kl = ((ratio - 1) - logratio).mean()
                epoch_kl += approx_kl / num_minibatches
                for k, x in (("policy_loss", pg_loss), ("value_loss", v_loss), ("entropy", entropy.mean()),
                             ("bounds_loss", b_loss), ("approx_kl", approx_kl),
                             ("clipfrac", ((ratio - 1).abs() > cfg.clip_coef).float().mean())):
                    sums[k] += x.detach()
        if cfg.kl_threshold is not None:
            adapt_learning_rate(optimizer, float(ppo_io.all_reduce_(epoch_kl)) / ppo_io.world_size(), cfg.kl_threshold)
    if agent.obs_rms is not None:
        agent.obs_rms.update(obs)
    stats = {k: float(v) / (cfg.update_epochs * num_minibatches) for k, v in sums.items()}
    var_y = returns.var()
    stats["explained_variance"] = float("nan") if var_y == 0 else float(1 - (returns - old_values).var() / var_y)
    stats["learning_rate"] = optimizer.param_groups[0]["lr"]
    stats["num_minibatches"] = num_minibatches
    return stats


# === The stage curriculum (paper, Types of curriculum) ==============================================================
class StageCurriculum:
    """Stage S = number of active objects. Each finished episode of stage S enters a window of the last `window`
    (--stage-window) such episodes; S advances when the window is full and its mean reaches `threshold` (paper: 90 %).
    Episodes of an older stage finishing after an advance are ignored. Checked once per update on every rank's
    episodes, so all ranks advance together."""

    def __init__(self, stage: int, max_stage: int, window: int, threshold: float, enabled: bool = True):
        self.stage, self.max_stage, self.threshold, self.enabled = stage, max_stage, threshold, enabled
        self.successes: collections.deque[float] = collections.deque(maxlen=window)

    def record(self, stages: torch.Tensor, successes: torch.Tensor) -> None:
        mine = stages.round().long() == self.stage
        self.successes.extend(successes[mine].float().tolist())

    @property
    def full(self) -> bool:
        return len(self.successes) == self.successes.maxlen

    @property
    def success_rate(self) -> float:
        return sum(self.successes) / len(self.successes) if self.successes else float("nan")

    def maybe_advance(self) -> bool:
        if self.enabled and self.stage < self.max_stage and self.full and self.success_rate >= self.threshold:
            self.stage += 1
            self.successes.clear()
            return True
        return False

    def state_dict(self) -> dict:
        return {"stage": self.stage, "successes": list(self.successes)}

    def load_state_dict(self, state: dict) -> None:
        self.stage = int(state["stage"])
        self.successes.clear()
        self.successes.extend(state["successes"])


# === The environment and the rollout ================================================================================
def make_env(args: Args, num_envs: int, seed: int, device: str, nthread: int):
    """StackEnv with the keyword arguments of the chosen curriculum (CURRICULA)."""
    from stack_env import StackEnv

    return StackEnv(num_envs, num_objects=args.num_objects, seed=seed, shape=args.shapes,
                    random_orientation=args.random_orientation, episode_length=episode_length_for(args, 1),
                    reward_scales=reward_overrides(args), distance=args.distance, start_noise=args.start_noise,
                    joint_penalty=args.joint_penalty, air_goal_single=args.air_goal_single,
                    table_threshold=args.table_threshold, orientation_ref=args.orientation_ref,
                    heights=args.heights, current_object=args.current_object, obs_clip=args.clip_observations,
                    backend=args.backend, device=device, nthread=nthread, compile=args.compile_env,
                    start_snapshots=args.start_snapshots, start_placed=args.start_placed,
                    relax_snapshot_grip=args.relax_snapshot_grip, open_snapshot_hand=args.open_snapshot_hand,
                    start_snapshots_of=args.start_snapshots_of, start_snapshots_at=args.start_snapshots_at,
                    dense_terms=args.dense_terms, gamma=args.gamma, observe_current=args.observe_current,
                    sub_goal_speed=args.sub_goal_speed, sub_goal_clear=args.sub_goal_clear, let_go_held=args.let_go_held,
                    start_near_goal=args.start_near_goal, hold_last_sub_goal=args.hold_last_sub_goal,
                    released_rule=args.released_rule, progress_terms=args.progress_terms,
                    slot_rise_max=args.observe_slot_rise_max, **CURRICULA[args.curriculum])


def set_stage(env, args: Args, stage: int, review: bool = False) -> None:
    """Stage S: S active objects from each env's next reset, and the stage's episode length from the next step, the
    running episodes' too (docs/interface.md). With `review` (the trainer) the first --review-stages of the envs run
    the stages 1 to S - 1 in turn."""
    per_env = torch.full((env.num_envs,), stage, dtype=torch.long)
    lower = round(args.review_stages * env.num_envs) if review and stage > 1 else 0
    per_env[:lower] = 1 + torch.arange(lower) % (stage - 1)
    env.set_active_objects(per_env)
    env.episode_length = episode_length_for(args, stage)


def reward_overrides(args: Args) -> dict[str, float]:
    """The lambdas that differ from the paper's (None: the paper's; the env knows the grasp lambda by shape)."""
    flagged = {term: getattr(args, field) for term, field in LAMBDA_FLAGS.items()}
    return {**args.reward_scales, **{term: v for term, v in flagged.items() if v is not None}}


EnvFn = Callable[..., object]


def collect_rollout(agent: Agent, env, obs: torch.Tensor, horizon: int, args: Args, timer: ppo_io.Timer) -> dict:
    """H steps of every env. Returns the PPO buffers [H, N, ...], the next observation and the finished
    episodes: one row per episode in the order they finished, columns `episode_keys` ("_t", the step, then
    the keys of infos["episode"], docs/interface.md)."""
    n, dev = env.num_envs, obs.device
    buf = {"obs": torch.zeros(horizon, n, obs.shape[1], device=dev),
           "actions": torch.zeros(horizon, n, *env.single_action_space.shape, device=dev)}
    for k in ("logprobs", "values", "rewards", "dones"):
        buf[k] = torch.zeros(horizon, n, device=dev)
    keys, rows, sim_resets = ["_t"], [], 0
    with ppo_io.torch_threads(args.rollout_torch_threads):
        for t in range(horizon):
            with timer("inference"), torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(obs)
            buf["obs"][t], buf["actions"][t], buf["logprobs"][t], buf["values"][t] = obs, action, logprob, value
            with timer("env"):
                obs, reward, terminated, truncated, infos = env.step(action)
            reward = reward.to(dev).float() * args.reward_multiplier
            bootstrap = (truncated & ~terminated).nonzero().squeeze(1)
            if bootstrap.numel():  # time limit: bootstrap through truncation, not through termination
                with timer("inference"), torch.no_grad():
                    reward[bootstrap] += args.gamma * agent.get_value(infos["final_obs"][bootstrap])
            buf["rewards"][t], buf["dones"][t] = reward, (terminated | truncated).float()
            if "episode" in infos:
                keys, done = ["_t", *infos["episode"]], infos["_episode"]
                rows.append(torch.stack([torch.full_like(buf["rewards"][t], t), *infos["episode"].values()], 1)[done])
            sim_resets += int(infos.get("sim_resets", 0))
    episodes = torch.cat(rows).float() if rows else torch.zeros(0, len(keys), device=dev)
    return {"buf": buf, "next_obs": obs, "episodes": episodes, "episode_keys": keys, "sim_resets": sim_resets}


# === Training: the state of a run, and the loop =====================================================================
@dataclass
class Run:
    """The training state: everything a checkpoint holds (per rank: RNG, env state, next observation)."""
    args: Args
    env: object
    agent: Agent
    model: nn.Module  # the agent, or its DistributedDataParallel wrapper under torchrun
    optimizer: torch.optim.Optimizer
    curriculum: StageCurriculum
    obs: torch.Tensor
    rank: int = 0
    world: int = 1
    global_step: int = 0
    update: int = 0
    elapsed: float = 0.0
    best_score: tuple = (-1, -1.0)

    def save(self, path: Optional[Path]) -> None:
        """Collective under torch.distributed (every rank sends its part); rank 0 writes atomically."""
        shared = {"args": asdict(self.args), "agent": self.agent.state_dict(), "optimizer": self.optimizer.state_dict(),
                  "curriculum": self.curriculum.state_dict(), "global_step": self.global_step, "update": self.update,
                  "elapsed": self.elapsed, "best_score": list(self.best_score)}
        mine = {"rng": ppo_io.rng_state(self.obs.device), "next_obs": self.obs,
                "env": self.env.state_dict() if hasattr(self.env, "state_dict") else None}
        ppo_io.save_checkpoint(path, shared, mine, self.rank, self.world)


def make_run(args: Args, env_fn: EnvFn, rank: int, world: int, local_rank: int) -> Run:
    """Seeded env, agent, optimiser and curriculum; restored from args.resume if given."""
    ckpt = ppo_io.load_checkpoint(args.resume, "--resume") if args.resume else None  # read first: a bad file stops
    source = ppo_io.load_checkpoint(args.init_from, "--init-from") if args.init_from else None  # nothing built yet
    random.seed(args.seed + rank)
    np.random.seed(args.seed + rank)
    torch.manual_seed(args.seed)  # the same initial network on every rank
    env_seed = args.seed + 10_000 * rank
    env = env_fn(args, num_envs=args.num_envs // world, seed=env_seed, device=ppo_io.resolve_device(args, local_rank),
                 nthread=ppo_io.cpu_share(args.env_threads))
    device = torch.device(env.device)
    agent = make_agent(args, env).to(device)
    # fused: one kernel for the whole parameter update (about 10 % of the update's time on 2 CPU cores)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-8, fused=True)
    torch.manual_seed(args.seed + rank)  # per-rank action sampling from here on
    curriculum = StageCurriculum(first_stage(args), last_stage(args), window=args.stage_window or args.num_envs,
                                 threshold=args.stage_threshold, enabled=args.curriculum in STAGED_CURRICULA)
    # DDP averages the gradients over ranks and broadcasts rank 0's parameters now. The normalisers are buffers
    # that every rank updates with the same all-reduced statistics, so they need no broadcast.
    model = DDP(agent, broadcast_buffers=False) if ppo_io.dist_on() else agent
    run = Run(args, env, agent, model, optimizer, curriculum, obs=torch.zeros(0, device=device), rank=rank,
              world=world)
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        optimizer.load_state_dict(ckpt["optimizer"])  # with the rate it had reached (the adaptive schedule's)
        saved = ckpt["args"]
        if (args.learning_rate, args.lr_schedule) != (saved.get("learning_rate"), saved.get("lr_schedule")):
            for group in optimizer.param_groups:  # a new rate or schedule on resume starts at --learning-rate
                group["lr"] = args.learning_rate
        curriculum.load_state_dict(ckpt["curriculum"])
        run.global_step, run.update, run.elapsed = ckpt["global_step"], ckpt["update"], ckpt["elapsed"]
        run.best_score = tuple(ckpt["best_score"])
    if source is not None:  # weights and normalisers only (ppo_cli.py set the stage and kept the network's shape)
        agent.load_state_dict(source["agent"])
        if agent.continuous and args.init_logstd != source["args"].get("init_logstd", Args.init_logstd):
            with torch.no_grad():  # a start noise asked for on the command line replaces the policy's learned one
                agent.actor_logstd.fill_(args.init_logstd)
    set_stage(env, args, curriculum.stage, review=True)
    obs = ppo_io.restore_rank_state(ckpt, rank, world, env, device) if ckpt is not None else None
    run.obs = obs if obs is not None else env.reset(seed=env_seed + run.global_step)[0]
    return run


def learn(run: Run, roll: dict, horizon: int, args: Args) -> dict[str, float]:
    """GAE over the rollout, then the PPO update on this rank's H * num_envs/world samples (args: the settings in
    force, --switch's once switched)."""
    agent, b = run.agent, roll["buf"]
    with torch.no_grad():
        next_value = agent.get_value(roll["next_obs"])
    advantages, returns = compute_gae(b["rewards"], b["values"], b["dones"], next_value, args.gamma, args.gae_lambda)
    batch = {k: b[k].flatten(0, 1) for k in ("obs", "actions", "logprobs", "values")}
    batch["advantages"], batch["returns"] = advantages.flatten(), returns.flatten()
    return ppo_update(run.model, run.optimizer, batch, ppo_config(args, horizon, run.world))


def ppo_config(args: Args, horizon: int, world: int) -> PPOConfig:
    """The Args fields of the same names, with the minibatch per process and the schedule's KL target."""
    same = {f.name: getattr(args, f.name) for f in dataclasses.fields(PPOConfig)}
    return PPOConfig(**{**same, "minibatch_size": max(1, minibatch_for(args, horizon) // world),
                        "kl_threshold": args.kl_threshold if args.lr_schedule == "adaptive" else None})


# What --switch may set: what a --resume may change about the loss and the return (ppo_cli.py).
SWITCHABLE = ("ent_coef", "gamma", *LAMBDA_FLAGS.values())


def switched(args: Args, best_score: tuple, stage: int) -> bool:
    """Whether the run's best full window (stage, success), which checkpoints keep, has reached (first stage,
    --switch-at), or the curriculum has moved past the first stage (a --switch-at above --stage-threshold). A use: the
    entropy bonus and the paper's success lambda while the hand learns to pinch and lift, then no bonus and a larger
    lambda once it lifts (docs/cpu_learning.md, "Levers once the hand lifts")."""
    first = first_stage(args)
    return args.switch_at is not None and (tuple(best_score) >= (first, args.switch_at) or stage > first)


def episode_stats(run: Run, roll: dict) -> dict:
    """Every rank's finished episodes of this rollout, in the order they finished (rank order on ties), fed to
    the curriculum's window; their means, success per stage, the window's statistics and the sim resets."""
    rows = ppo_io.all_gather_rows(roll["episodes"])
    ep = dict(zip(roll["episode_keys"], rows[torch.sort(rows[:, 0], stable=True).indices].T))
    cur, out = run.curriculum, {"episodes": float(rows.shape[0])}
    if "normal_start" in ep:  # --start-snapshots, --start-placed, --start-near-goal: those episodes count apart
        restarted = ep.pop("normal_start") < 0.5
        out["restarted"] = float(restarted.float().mean()) if len(restarted) else 0.0
        if "success" in ep and bool(restarted.any()):
            out["success_restarted"] = float(ep["success"][restarted].mean())
        ep = {k: v[~restarted] for k, v in ep.items()}
    if "stage" in ep and "success" in ep:
        cur.record(ep["stage"], ep["success"])
        stage = ep["stage"].round().long()
        out.update({f"success_stage_{s}": float(ep["success"][stage == s].mean()) for s in stage.unique().tolist()})
    # nanmean: a diverged simulation's episode reads NaN distances (unknown); it still counts for the rest
    out.update({k: float(v.nanmean()) for k, v in ep.items() if len(v) and not k.startswith("_") and k != "stage"})
    out["sim_resets"] = int(ppo_io.all_reduce_(torch.tensor([roll["sim_resets"]], device=rows.device))[0])
    return {**out, "stage": cur.stage, "success_window": cur.success_rate, "window_episodes": len(cur.successes),
            "window_full": cur.full}


def advance_curriculum(run: Run) -> int:
    """Next stage if the window says so; the env gets it at each env's next reset (docs/interface.md)."""
    if run.curriculum.maybe_advance():
        set_stage(run.env, run.args, run.curriculum.stage, review=True)
    return run.curriculum.stage


def train(args: Args, env_fn: EnvFn = make_env) -> dict:
    """Train. Returns {"agent", "curriculum", "history", "run_dir"}."""
    validate(args)
    rank, world, local_rank = ppo_io.setup_distributed(args)
    if args.num_envs % world or (args.minibatch_size or 0) % world:
        raise ValueError(f"--num-envs {args.num_envs} and --minibatch-size {args.minibatch_size} must be "
                         f"divisible by the number of processes ({world})")
    if not args.resume and args.run_name is None:
        args = dataclasses.replace(args, run_name=ppo_io.auto_run_name(args))  # recorded in the checkpoints
    if rank == 0:
        ppo_io.check_run_dir(args)
    torch.set_num_threads(ppo_io.cpu_share(args.torch_threads))
    run = make_run(args, env_fn, rank, world, local_rank)
    device = run.obs.device
    if args.resume and run.global_step >= args.total_timesteps:
        if rank == 0:
            print(f"[ppo] {args.resume} finished at {run.global_step:,} of --total-timesteps {args.total_timesteps:,}"
                  f" steps: nothing to do; extend it with --resume {args.resume} --total-timesteps N > "
                  f"{run.global_step:,}")
        return {"agent": run.agent, "curriculum": run.curriculum, "history": [], "run_dir": None}
    run_dir, writer = ppo_io.open_run_dir(args, world, run.global_step) if rank == 0 else (None, None)
    total = args.total_timesteps
    if rank == 0:
        h = horizon_for(args, run.curriculum.stage)
        print(ppo_io.start_banner(args, run, run_dir, world, h, minibatch_for(args, h)), flush=True)
    timer, stopper, history = ppo_io.Timer(device), ppo_io.GracefulStop(), []
    start, step0, elapsed0, env_time0 = time.time(), run.global_step, run.elapsed, 0.0
    live = args
    try:
        while run.global_step < total:
            horizon = horizon_for(args, run.curriculum.stage)
            # from this rollout on (a resumed run: its first)
            if live is args and switched(args, run.best_score, run.curriculum.stage):
                live = dataclasses.replace(args, **args.switch)
                run.env.set_reward_scales(reward_overrides(live))
                run.env.gamma = live.gamma  # the progress form's discount follows the trainer's
                if rank == 0:
                    print(f"[ppo] success window {run.best_score[1]:.3f} at stage {run.best_score[0]}: --switch "
                          + " ".join(f"{k} {v:g}" for k, v in args.switch.items()), flush=True)
            roll = collect_rollout(run.agent, run.env, run.obs, horizon, live, timer)  # live: its bootstrap's gamma
            run.obs = roll["next_obs"]
            with timer("update"):
                stats = learn(run, roll, horizon, live)
            # a non-finite loss or weight stops the run before anything of this update is saved
            ppo_io.check_finite(run.agent, stats, run.update + 1, run.global_step + horizon * args.num_envs)
            run.global_step += horizon * args.num_envs
            run.update += 1
            run.elapsed = elapsed0 + time.time() - start
            env_time, env_time0 = timer.totals["env"] - env_time0, timer.totals["env"]
            r = {"update": run.update, "global_step": run.global_step, "horizon": horizon, "elapsed_s": run.elapsed,
                 "episode_length_limit": episode_length_for(args, run.curriculum.stage),
                 "sps": (run.global_step - step0) / max(time.time() - start, 1e-9),
                 "env_sps": horizon * args.num_envs / max(env_time, 1e-9),  # ranks step concurrently
                 "switched": float(live is not args), "ent_coef": live.ent_coef,
                 **stats, **episode_stats(run, roll)}
            if r["window_full"] and (r["stage"], r["success_window"]) > run.best_score:
                run.best_score = (r["stage"], r["success_window"])  # best by success at the highest stage
                run.save(run_dir / "best.pt" if run_dir else None)  # before an advance: its stage is r["stage"]
                if run_dir is not None:  # small policy-only copy of the best policy of each stage
                    ppo_io.save_policy(run, run_dir / f"policy_stage{r['stage']}.pt", r["success_window"])
            r["next_stage"] = advance_curriculum(run)
            history.append(r)
            if writer is not None:
                ppo_io.log_update(writer, r, run.global_step)
                print(ppo_io.progress_line(r, total, args.num_objects, run.elapsed), flush=True)
            stop = torch.tensor([float(stopper.requested)], device=device)
            if bool(ppo_io.all_reduce_(stop, dist.ReduceOp.MAX if ppo_io.dist_on() else None)[0]):
                run.save(run_dir / "last.pt" if run_dir else None)
                if run_dir is not None:
                    print(f"[ppo] saved {run_dir / 'last.pt'}; continue with --resume {run_dir / 'last.pt'}")
                break
            if run.update % args.save_interval == 0:
                run.save(run_dir / "last.pt" if run_dir else None)
        else:
            for name in ("final.pt", "last.pt"):
                run.save(run_dir / name if run_dir else None)
            if run_dir is not None:
                done = ", ".join(sorted(p.name for p in run_dir.glob("*.pt")))
                print(f"[ppo] done: {run.global_step:,} steps in {ppo_io.fmt_time(run.elapsed)}, stage "
                      f"{run.curriculum.stage}; checkpoints in {run_dir} ({done})", flush=True)
    finally:
        stopper.restore()
        if writer is not None:
            writer.close()
    if ppo_io.dist_on():
        dist.barrier()
    return {"agent": run.agent, "curriculum": run.curriculum, "history": history, "run_dir": run_dir}


# === Derived settings ===============================================================================================
def minibatch_for(args: Args, horizon: int) -> int:
    """Samples per gradient step over all ranks: --minibatch-size, else the rollout cut into --num-minibatches."""
    return args.minibatch_size or max(1, math.ceil(horizon * args.num_envs / args.num_minibatches))


def horizon_for(args: Args, stage: int) -> int:
    return args.horizon_curriculum * stage if args.horizon_curriculum else args.horizon


def episode_length_for(args: Args, stage: int) -> int:
    scaled = args.horizon_curriculum and not args.fixed_episode_length  # Table 4: the episode length scales with H
    return args.horizon_curriculum * stage if scaled else args.episode_length


def default_hidden(args: Args) -> tuple[int, ...]:  # None: the paper's, one more layer for tetrominoes
    return tuple(args.hidden) if args.hidden is not None else (256,) * (4 if args.shapes == "tetrominoes" else 3)


def make_agent(args: Args, env) -> Agent:
    return Agent(env.obs_dim, env.single_action_space, hidden=default_hidden(args),
                 **{k: getattr(args, k) for k in ("normalize_obs", "normalize_value", "init_logstd", "separate_critic")})


def first_stage(args: Args) -> int:
    if args.curriculum not in STAGED_CURRICULA:
        return args.num_objects
    return 1 if args.start_stage is None else args.start_stage


def last_stage(args: Args) -> int:
    return args.num_objects if args.max_stage is None else args.max_stage


def validate(args: Args) -> None:
    """The command line's checks (ppo_cli.py), for Args built in code too: a ValueError naming the bad value."""
    import ppo_cli  # noqa: PLC0415  (it imports this module)

    ppo_cli.validate(args)


def main(argv: Optional[list[str]] = None) -> None:
    """`python ppo_stack.py ...`: the command line, ppo_cli.py (train, --resume, --eval, --plot)."""
    import ppo_cli  # noqa: PLC0415  (it imports this module)

    ppo_cli.main(argv)


if __name__ == "__main__":
    sys.modules.setdefault("ppo_stack", sys.modules[__name__])  # the command line and its tools import this module
    main()
