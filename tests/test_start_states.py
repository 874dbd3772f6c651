"""The options beyond the paper for stage 2 and on: the release's released term (a placed object the hand has let go)
and the start-state curriculum (episodes that restart a state an earlier episode reached at a sub-goal), and how the
trainer keeps those episodes out of the stage window and the logged success.

Expected values come from MuJoCo's own state (an MjData of one environment) and from numbers set here by hand."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

import ppo_stack
from stack_env import StackEnv

TABLE_TOP, HALF = 0.15, 0.03


def put(env, i, positions, robot_q=None):
    """Write env i's objects (upright, at rest) to positions {object: xyz}, the rest of its state unchanged."""
    m = env.model
    qpos, qvel = env.physics._qpos[i].copy(), np.zeros(m.nv)
    for j, p in positions.items():
        a = int(m.joint(f"object{j}").qposadr[0])
        qpos[a:a + 7] = (*p, 1.0, 0.0, 0.0, 0.0)
    env.physics.reset(torch.tensor([i]), torch.from_numpy(qpos[None]), torch.from_numpy(qvel[None]),
                      env.targets[i:i + 1].double())


def grasp_point(env, i):
    """The grasp test's point: the finger bodies' midpoint lowered by 4 cm (docs/reference.md), from MuJoCo."""
    d = env.physics.mjdata(i)
    return 0.5 * (d.body("left_finger").xpos + d.body("right_finger").xpos) - (0.0, 0.0, 0.04)


def test_released_pays_each_placed_object_the_hand_is_away_from_on_every_axis():
    """env 0: the first object in its slot, the hand far away: paid. env 1: the first object in its slot, the grasp
    point 1 cm from it across x but 10 cm in y and z: not let go by the release's every-axis rule. env 2: nothing
    placed. The lambda multiplies the count."""
    env = StackEnv(3, 3, seed=4, active_objects=2, reward_scales={"released": 2.0})
    env.reset()
    far = (0.40, 0.28), (0.72, 0.28), (0.72, -0.28)  # cells away from the tower sites below
    for i in range(3):
        gp = grasp_point(env, i)
        slot = np.array([0.45, -0.2, TABLE_TOP + HALF]) if i != 1 else np.array([gp[0] + 0.01, gp[1] + 0.10,
                                                                                  TABLE_TOP + HALF])
        assert i != 1 or (np.abs(slot - gp) > [0.005, 0.09, 0.05]).all(), "test set-up: where the hand is"
        env.goal[i] = torch.tensor(slot if i != 2 else (0.45, -0.2, 0.40), dtype=torch.float32)
        order = env.order[i].tolist()
        put(env, i, {order[0]: slot, order[1]: (*far[1], TABLE_TOP + HALF + 1e-3),
                     order[2]: (*far[2], TABLE_TOP + HALF + 1e-3)})
    _, _, _, _, infos = env.step(torch.zeros(3, 9))
    assert infos["reward_terms"]["objects_on_target"].tolist() == [1.0, 1.0, 0.0]
    assert infos["reward_terms"]["released"].tolist() == [2.0, 0.0, 0.0]
    assert StackEnv(1, 3).reward_scales["released"] == 0.0  # not a term of the paper's reward: off unless set


def test_released_rule_above_counts_an_object_the_hand_has_risen_clear_of():
    """env 0: the first object in its slot on the table right under the grasp point (within 5 mm across x and y, the
    finger midpoint more than 9 cm over its centre): not let go by the release's every-axis test, let go by
    released_rule "above". env 1: the object in its slot with its centre 2.5 cm under the grasp point, between the
    open fingers (the midpoint less than 8 cm over it after the step, where the pads can hold it): let go by
    neither. A bad
    choice is refused."""
    paid = {}
    for rule in ("release", "above"):
        env = StackEnv(2, 3, seed=4, active_objects=2, reward_scales={"released": 2.0}, released_rule=rule)
        env.reset()
        for i in range(2):
            gp = grasp_point(env, i)
            slot = np.array([gp[0] + 0.005, gp[1] - 0.005, TABLE_TOP + HALF if i == 0 else gp[2] - 0.025])
            assert i == 1 or gp[2] + 0.04 - slot[2] > 0.10, "test set-up: the hand clear over the slot"
            env.goal[i] = torch.tensor(slot, dtype=torch.float32)
            order = env.order[i].tolist()
            put(env, i, {order[0]: slot, order[1]: (0.72, 0.28, TABLE_TOP + HALF + 1e-3),
                         order[2]: (0.72, -0.28, TABLE_TOP + HALF + 1e-3)})
        _, _, _, _, infos = env.step(torch.zeros(2, 9))
        assert infos["reward_terms"]["objects_on_target"].tolist() == [1.0, 1.0], rule
        over = grasp_point(env, 1)[2] + 0.04 - env.physics.mjdata(1).body(f"object{env.order[1, 0]}").xpos[2]
        assert over < 0.08, "test set-up: env 1's object stays between the fingers, under the 9 cm"
        paid[rule] = infos["reward_terms"]["released"].tolist()
    assert paid == {"release": [0.0, 0.0], "above": [2.0, 0.0]}, paid
    with pytest.raises(ValueError, match="released_rule"):
        StackEnv(1, 3, released_rule="any")


def test_start_snapshots_restart_a_stored_sub_goal_state_with_its_bonus_collected():
    env = StackEnv(3, 3, seed=5, start_snapshots=0.999, episode_length=20)
    env.set_active_objects([2, 2, 1])
    env.reset()
    first = env.order[0, 0].item()
    env.goal[0] = torch.tensor((0.45, -0.2, TABLE_TOP + HALF))
    put(env, 0, {first: (0.45, -0.2, TABLE_TOP + HALF)})
    _, _, _, _, infos = env.step(torch.zeros(3, 9))
    assert infos["reward_terms"]["sub_goal_bonus"][0] == 150.0 and env._snap_count == 1  # stored
    stored = {"qpos": env.physics._qpos[0].copy(), "goal": env.goal[0].clone(), "order": env.order[0].clone(),
              "targets": env.targets[0].clone()}
    env.t[1:] = env.episode_length - 1  # envs 1 (stage 2) and 2 (stage 1) end on the next step and restart
    obs, _, _, truncated, infos = env.step(torch.zeros(3, 9))
    assert truncated[1:].all() and infos["episode"]["normal_start"][1:].tolist() == [1.0, 1.0]
    assert env.from_start_state.tolist() == [False, True, False]  # a stage-1 episode always starts normally
    np.testing.assert_allclose(env.physics._qpos[1], stored["qpos"], atol=1e-6)  # float32 copies of the state
    assert torch.equal(env.goal[1], stored["goal"]) and torch.equal(env.order[1], stored["order"])
    assert torch.equal(env.targets[1], stored["targets"]) and env.t[1] == 1
    assert env.ever_placed[1].tolist() == [True, False, False]
    _, _, _, _, infos = env.step(torch.zeros(3, 9))
    assert infos["reward_terms"]["sub_goal_bonus"][1] == 0.0  # collected before the snapshot: not paid again
    assert infos["reward_terms"]["objects_on_target"][1] == 1.0  # the first object still rests in its slot
    env.t[1] = env.episode_length - 1
    _, _, _, _, infos = env.step(torch.zeros(3, 9))
    assert infos["_episode"][1] and infos["episode"]["normal_start"][1] == 0.0
    # the ring and the episodes' origins are part of the state a resumed run continues from
    state = env.state_dict()
    other = StackEnv(3, 3, seed=6, start_snapshots=0.999, episode_length=20)
    other.load_state_dict(state)
    assert torch.equal(other.from_start_state, env.from_start_state) and other._snap_count == 1


def test_start_snapshots_of_failed_stores_a_sub_goal_state_only_once_its_episode_has_failed():
    """start_snapshots_of="failed": env 0 places its first cube and then runs out of time: its state at the sub-goal
    joins the ring when the episode ends, and not before. Env 1 places its first cube and then completes the tower:
    nothing stored. Env 2 reaches no sub-goal: nothing stored. A restart of env 0's state that fails again is not
    stored again (a state the policy always fails from would copy itself over the ring)."""
    env = StackEnv(3, 3, seed=5, start_snapshots=0.999, start_snapshots_of="failed", episode_length=20)
    env.set_active_objects(2)
    env.reset()
    slot = (0.45, -0.2, TABLE_TOP + HALF)
    for i in (0, 1):
        env.goal[i] = torch.tensor(slot)
        put(env, i, {env.order[i, 0].item(): slot})
    env.step(torch.zeros(3, 9))
    assert env.ever_placed[:, 0].tolist() == [True, True, False]
    assert env._snap_count == 0 and env._has_candidate.tolist() == [True, True, False]  # held, not stored
    at_sub_goal = env.physics._qpos[0].copy()
    put(env, 1, {env.order[1, 0].item(): slot, env.order[1, 1].item(): (0.45, -0.2, TABLE_TOP + 3 * HALF + 1e-3)})
    env.t[2] = env.episode_length - 1
    _, _, terminated, truncated, _ = env.step(torch.zeros(3, 9))
    assert terminated.tolist() == [False, True, False] and truncated.tolist() == [False, False, True]
    assert env._snap_count == 0 and env._has_candidate.tolist() == [True, False, False]  # a success stores nothing
    assert not env.from_start_state[1:].any()
    env.t[0] = env.episode_length - 1
    _, _, _, truncated, _ = env.step(torch.zeros(3, 9))
    assert truncated[0] and env._snap_count == 1  # the failed episode's sub-goal state, stored at its end
    np.testing.assert_allclose(env._snap["qpos"][0].numpy(), at_sub_goal, atol=1e-6)
    assert env.from_start_state[0] and not env._has_candidate.any()  # env 0 restarted that state
    np.testing.assert_allclose(env.physics._qpos[0], at_sub_goal, atol=1e-6)
    env.t[0] = env.episode_length - 1
    env.step(torch.zeros(3, 9))
    assert env.from_start_state[0] and env._snap_count == 1  # restarted again; the failed restart not stored
    other = StackEnv(3, 3, seed=6, start_snapshots=0.999, start_snapshots_of="failed", episode_length=20)
    env._has_candidate[2], env._candidate["qpos"][2] = True, 0.5  # a candidate held across a resume
    other.load_state_dict(env.state_dict())
    assert other._has_candidate.tolist() == [False, False, True] and (other._candidate["qpos"][2] == 0.5).all()
    with pytest.raises(ValueError, match="start_snapshots_of='some'"):
        StackEnv(1, 3, start_snapshots=0.5, start_snapshots_of="some")


@pytest.mark.parametrize("bad", [1.0, -0.1, float("nan")])
def test_start_snapshots_must_be_a_fraction_below_one(bad):
    with pytest.raises(ValueError, match="start_snapshots"):
        StackEnv(1, 3, start_snapshots=bad)


def test_the_window_and_the_logged_success_count_only_normal_starts():
    cur = ppo_stack.StageCurriculum(2, 3, window=10, threshold=0.9)
    run = types.SimpleNamespace(curriculum=cur)
    keys = ["_t", "success", "stage", "normal_start", "l"]
    rows = torch.tensor([[0, 1.0, 2, 0, 30], [1, 0.0, 2, 1, 150], [2, 1.0, 2, 0, 40], [3, 1.0, 2, 1, 60]])
    out = ppo_stack.episode_stats(run, {"episodes": rows, "episode_keys": keys, "sim_resets": 0})
    assert list(cur.successes) == [0.0, 1.0]  # the two normal starts, in the order they finished
    assert out["success_stage_2"] == 0.5 and out["success_restarted"] == 1.0 and out["restarted"] == 0.5
    assert out["l"] == 105.0  # the episode means too are over the normal starts


def test_start_placed_towers_rest_in_their_slots_touch_nothing_else_and_are_not_paid_again():
    """Stage 2 and 3 envs begin with 1 (stage 2) or 1-2 (stage 3) objects of the order in their slots; after 30 steps
    of holding still they still rest there (MuJoCo's positions and speeds), no other object touches them (MuJoCo's
    contact list), their bonus is not paid again, and the episodes count as not begun normally."""
    n = 48
    env = StackEnv(n, 3, seed=7, start_placed=0.999, air_goal_single=False)
    env.set_active_objects([2] * 24 + [3] * 23 + [1])
    env.reset()
    placed = env.ever_placed.clone()
    assert placed[:24].sum(1).tolist() == [1] * 24 and not placed[47].any()  # stage 1: a normal start
    assert set(placed[24:47].sum(1).tolist()) == {1, 2}
    _, _, _, _, infos = env.step(torch.zeros(n, 9))
    assert (infos["reward_terms"]["sub_goal_bonus"][:47] == 0).all()
    for _ in range(29):
        env.step(torch.zeros(n, 9))
    m = env.model
    for i in range(47):
        d = env.physics.mjdata(i)
        k = int(placed[i].sum())
        tower = env.order[i, :k].tolist()
        for pos, j in enumerate(tower):
            a, v = int(m.joint(f"object{j}").qposadr[0]), int(m.joint(f"object{j}").dofadr[0])
            slot = env.goal[i].double().numpy() + (0, 0, pos * 0.06)
            assert (np.abs(d.qpos[a:a + 3] - slot) <= 0.03).all(), (i, pos, d.qpos[a:a + 3], slot)
            assert np.abs(d.qvel[v:v + 6]).max() < 0.05, (i, j)
        bodies = {m.body(f"object{j}").id for j in range(3)}
        for c in d.contact[:d.ncon]:
            pair = {m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]}
            if pair & {m.body(f"object{j}").id for j in tower}:  # a tower object touches the table or the one below
                other = pair - {m.body(f"object{j}").id for j in tower}
                assert not (other & bodies), (i, pair)
        assert infos["episode"]["normal_start"][i] == 0.0 or not env.from_start_state[i]
    assert env.from_start_state[:47].all() and not env.from_start_state[47]
    assert (env.physics._qpos[:, [m.joint("joint1").qposadr[0]]] != 0).all()  # the arm at its start pose


def test_start_snapshots_at_placed_takes_the_state_where_an_object_first_rests_in_its_slot():
    """start_snapshots_at="placed", with a clear rule that holds every sub-goal back (the hand is never 0.5 m above the
    cube): env 0's first cube put in its slot is stored on that step with its sub-goal not counted, and not again on the
    steps it stays there. A restart of it (env 1) begins with the cube marked as seen in its slot and stores nothing.
    With the default ("sub-goal") the same steps store nothing. The marks survive a state_dict round trip; a ring saved
    before they existed takes them from the sub-goals collected."""
    slot = (0.45, -0.2, TABLE_TOP + HALF)
    stored = {}
    for at in ("sub-goal", "placed"):
        env = StackEnv(2, 3, seed=5, start_snapshots=0.999, start_snapshots_at=at, sub_goal_clear=0.5, episode_length=20)
        env.set_active_objects(2)
        env.reset()
        env.goal[0] = torch.tensor(slot)
        put(env, 0, {env.order[0, 0].item(): slot})
        _, _, _, _, infos = env.step(torch.zeros(2, 9))
        assert infos["reward_terms"]["objects_on_target"][0] == 1.0 and not env.ever_placed[0, 0]  # held back
        assert float(env.physics.mjdata(0).body("hand").xpos[2]) - slot[2] < 0.5, "test set-up: the hand below 0.5 m"
        assert env.in_slot_seen[:, 0].tolist() == [True, False]
        stored[at] = env._snap_count, env.physics._qpos[0].copy()
        env.step(torch.zeros(2, 9))
        assert env._snap_count == stored[at][0] and env.in_slot_seen[0, 0]  # still in its slot: not stored again
    assert stored["sub-goal"][0] == 0 and stored["placed"][0] == 1
    np.testing.assert_allclose(env._snap["qpos"][0].numpy(), stored["placed"][1], atol=1e-6)
    assert env._snap["in_slot_seen"][0].tolist() == [True, False, False] and not env._snap["ever_placed"][0].any()
    env.t[1] = env.episode_length - 1
    env.step(torch.zeros(2, 9))  # env 1 restarts env 0's stored state
    assert env.from_start_state[1] and env.in_slot_seen[1].tolist() == [True, False, False]
    assert not env.ever_placed[1].any()
    env.step(torch.zeros(2, 9))
    assert env._snap_count == 1  # the restart's cube, seen in its slot already: nothing stored
    other = StackEnv(2, 3, seed=6, start_snapshots=0.999, start_snapshots_at="placed", episode_length=20)
    other.load_state_dict(env.state_dict())
    assert torch.equal(other.in_slot_seen, env.in_slot_seen) and torch.equal(other._snap["in_slot_seen"],
                                                                            env._snap["in_slot_seen"])
    old = env.state_dict()
    del old["start_state_ring"]["in_slot_seen"]
    env._snap["ever_placed"][0, 2] = True
    old["start_state_ring"]["ever_placed"] = env._snap["ever_placed"]
    del old["in_slot_seen"]
    other.load_state_dict(old)
    assert torch.equal(other._snap["in_slot_seen"], env._snap["ever_placed"])
    assert torch.equal(other.in_slot_seen, env.ever_placed)  # the live marks too: the sub-goals collected
    with pytest.raises(ValueError, match="start_snapshots_at='both'"):
        StackEnv(1, 3, start_snapshots=0.5, start_snapshots_at="both")


def test_relax_snapshot_grip_puts_a_restarted_state_s_finger_targets_at_its_fingers():
    """With relax_snapshot_grip the restarted episode's finger targets equal the fingers' positions in the stored state
    (MuJoCo's qpos), the arm's targets and the physical state are the stored ones; without it the stored targets."""
    for relax in (False, True):
        env = StackEnv(2, 3, seed=5, start_snapshots=0.999, episode_length=20, relax_snapshot_grip=relax)
        env.set_active_objects(2)
        env.reset()
        first = env.order[0, 0].item()
        env.goal[0] = torch.tensor((0.45, -0.2, TABLE_TOP + HALF))
        env.targets[0, 7:] = 0.0  # a squeeze: the finger targets closed far inside whatever the fingers hold
        put(env, 0, {first: (0.45, -0.2, TABLE_TOP + HALF)})
        env.step(torch.zeros(2, 9))
        m = env.model
        fingers = [int(m.joint(n).qposadr[0]) for n in ("finger_joint1", "finger_joint2")]
        stored_q, stored_targets = env.physics._qpos[0].copy(), env.targets[0].clone()
        env.t[1] = env.episode_length - 1
        env.step(torch.zeros(2, 9))
        assert env.from_start_state[1]
        np.testing.assert_allclose(env.physics._qpos[1], stored_q, atol=1e-6)
        assert torch.equal(env.targets[1, :7], stored_targets[:7])
        expected = torch.tensor(stored_q[fingers], dtype=torch.float32) if relax else stored_targets[7:]
        torch.testing.assert_close(env.targets[1, 7:], expected, atol=1e-6, rtol=0)
        # the fingers were still closing on the targets when the state was stored: relaxing moved the targets
        assert not relax or float((expected - stored_targets[7:]).abs().max()) > 0.005


def test_open_snapshot_hand_begins_a_restarted_state_with_the_hand_let_go():
    """With open_snapshot_hand=1 a restarted state's fingers and finger targets are fully open (the finger joints'
    upper limits) and still, everything else the stored state; the placed object, let go, stays in its slot for 20
    zero-action steps and let_go pays its full scale on each. A fraction 0.5 opens about half of the restarts."""
    env = StackEnv(2, 3, seed=5, start_snapshots=0.999, episode_length=40, open_snapshot_hand=1.0,
                   reward_scales={"let_go": 3.0})
    env.set_active_objects(2)
    env.reset()
    first = env.order[0, 0].item()
    slot = (0.45, -0.2, TABLE_TOP + HALF)
    env.goal[0] = torch.tensor(slot)
    put(env, 0, {first: slot})
    env.step(torch.zeros(2, 9))  # the sub-goal achieved: env 0's state is stored
    m = env.model
    fingers = [int(m.joint(n).qposadr[0]) for n in ("finger_joint1", "finger_joint2")]
    finger_dofs = [int(m.joint(n).dofadr[0]) for n in ("finger_joint1", "finger_joint2")]
    stored_q, stored_targets = env.physics._qpos[0].copy(), env.targets[0].clone()
    env.t[1] = env.episode_length - 1
    env.step(torch.zeros(2, 9))
    assert env.from_start_state[1] and env.ever_placed[1, 0]
    upper = m.jnt_range[[m.joint(n).id for n in ("finger_joint1", "finger_joint2")], 1]
    np.testing.assert_allclose(env.physics._qpos[1, fingers], upper, atol=1e-6)
    assert np.abs(env.physics._qvel[1, finger_dofs]).max() == 0.0
    others = [i for i in range(m.nq) if i not in fingers]
    np.testing.assert_allclose(env.physics._qpos[1, others], stored_q[others], atol=1e-6)
    assert torch.equal(env.targets[1, :7], stored_targets[:7])
    torch.testing.assert_close(env.targets[1, 7:], torch.tensor(upper, dtype=torch.float32), atol=1e-6, rtol=0)
    for _ in range(20):
        _, _, _, _, infos = env.step(torch.zeros(2, 9))
        assert abs(infos["reward_terms"]["let_go"][1].item() - 3.0) < 1e-4
    a = int(m.joint(f"object{first}").qposadr[0])
    assert (np.abs(env.physics._qpos[1, a:a + 3] - np.array(slot)) <= 0.03).all()
    half = StackEnv(64, 3, seed=2, start_snapshots=0.999, episode_length=5, open_snapshot_hand=0.5)
    half.set_active_objects(2)
    half.reset()
    half.targets[:, 7:] = 0.01  # stored targets a restart keeps unless it opens the hand
    half._store_snapshots(half._state_of(torch.arange(64)))  # every env's state stored
    half.t[:] = half.episode_length - 1
    half.step(torch.zeros(64, 9))
    opened = (half.targets[:, 7:] == torch.tensor(upper, dtype=torch.float32)).all(1)
    assert half.from_start_state.sum() >= 60 and 16 <= int(opened.sum()) <= 48
    kept = half.from_start_state & ~opened
    assert (half.targets[kept, 7:] == 0.01).all()
    with pytest.raises(ValueError, match="open_snapshot_hand=1.5"):
        StackEnv(1, 3, start_snapshots=0.5, open_snapshot_hand=1.5)


def test_let_go_pays_the_finger_targets_opening_while_the_last_placed_object_rests_in_its_slot():
    """Stage 2, the first object's sub-goal achieved in envs 0-2. env 0: it rests in its slot, the hand away, the
    finger targets at 3.5 cm each: paid lambda * 0.07 / (fully open 0.08).
    env 1: the same with the object moved off its slot: 0. env 2: in its slot, but the second object at the grasp
    point (the hand at the current object): 0. env 3: no sub-goal achieved: 0. The absolute reward refuses it."""
    env = StackEnv(4, 3, seed=4, active_objects=2, reward_scales={"let_go": 2.0})
    env.reset()
    m = env.model
    fingers = [int(m.joint(n).qposadr[0]) for n in ("finger_joint1", "finger_joint2")]
    slot = (0.45, -0.2, TABLE_TOP + HALF)
    for i in range(4):
        env.goal[i] = torch.tensor(slot)
        env.targets[i, 7:] = 0.035  # the fingers held open at 3.5 cm each: a gap of 7 cm
        order = env.order[i].tolist()
        second = tuple(grasp_point(env, i)) if i == 2 else (0.72, 0.28, TABLE_TOP + HALF + 1e-3)
        put(env, i, {order[0]: slot if i != 1 else (0.40, 0.28, TABLE_TOP + HALF + 1e-3), order[1]: second,
                     order[2]: (0.72, -0.28, TABLE_TOP + HALF + 1e-3)})
        qpos = env.physics._qpos[i].copy()
        qpos[fingers] = 0.035
        env.physics.reset(torch.tensor([i]), torch.from_numpy(qpos[None]), torch.zeros(1, m.nv, dtype=torch.float64),
                          env.targets[i:i + 1].double())
    env.ever_placed[:3, 0] = True
    _, _, _, _, infos = env.step(torch.zeros(4, 9))
    gap = sum(env.physics.mjdata(0).qpos[f] for f in fingers)
    assert 0.065 < gap < 0.075, "test set-up: the fingers stay open"
    paid = infos["reward_terms"]["let_go"]
    assert abs(paid[0].item() - 2.0 * 0.07 / 0.08) < 1e-4
    assert paid[1:].tolist() == [0.0, 0.0, 0.0]
    assert StackEnv(1, 3).reward_scales["let_go"] == 0.0  # not a term of the paper's reward: off unless set
    with pytest.raises(ValueError, match="let_go"):
        StackEnv(1, 3, reward_mode="absolute", reward_scales={"let_go": 1.0})


def settled_term_is_zero_off_by_default_and_gated(env, term):
    """A speed term of an env left to settle for 20 steps is 0 (within 1e-2); it is off unless set (not a term of the
    paper's reward), and the absolute reward refuses it."""
    for _ in range(20):
        _, _, _, _, infos = env.step(torch.zeros(env.num_envs, 9))
    assert infos["reward_terms"][term].abs().max() < 1e-2
    assert StackEnv(1, 3).reward_scales[term] == 0.0
    with pytest.raises(ValueError, match=term):
        StackEnv(1, 3, reward_mode="absolute", reward_scales={term: 1.0})


def test_disturb_pays_the_horizontal_speed_of_the_other_active_objects():
    """Stage 2, every object on the table, each pushed across it (MuJoCo's free-joint velocities set by hand, a
    different speed per object). env 0: no sub-goal yet, so the current object is the first of the order; env 1: the
    first sub-goal achieved, so the current object is the second. The term, read after one step, is -lambda times the
    speed in xy, as MuJoCo has it then, of the other active object; the current object's own sliding, the largest,
    and the inactive third object's are not in it. At rest it is 0; the absolute reward refuses it."""
    env = StackEnv(2, 3, seed=6, active_objects=2, reward_scales={"disturb": 3.0})
    env.reset()
    m = env.model
    cells = ((0.40, 0.28), (0.72, 0.28), (0.72, -0.28))
    push = {0: (0.30, -0.10), 1: (-0.20, 0.25), 2: (0.05, 0.40)}  # m/s in x, y by object
    adr = {j: (int(m.joint(f"object{j}").qposadr[0]), int(m.joint(f"object{j}").dofadr[0])) for j in range(3)}
    for i in range(2):
        put(env, i, {j: (*cells[j], TABLE_TOP + HALF + 1e-3) for j in range(3)})
        qvel = np.zeros(m.nv)
        for j, (vx, vy) in push.items():
            qvel[adr[j][1]:adr[j][1] + 2] = (vx, vy)
        current = env.order[i, i].item()  # env 1 has its first sub-goal: the second object of its order is current
        qvel[adr[current][1]:adr[current][1] + 2] = (0.9, 0.0)  # the fastest: would dominate if it were counted
        env.physics.reset(torch.tensor([i]), torch.from_numpy(env.physics._qpos[i].copy()[None]),
                          torch.from_numpy(qvel[None]), env.targets[i:i + 1].double())
    env.ever_placed[1, 0] = True
    _, _, _, _, infos = env.step(torch.zeros(2, 9))
    paid = infos["reward_terms"]["disturb"]
    for i in range(2):
        d = env.physics.mjdata(i)
        speed = {j: float(np.linalg.norm(d.qvel[adr[j][1]:adr[j][1] + 2])) for j in range(3)}
        current, other, inactive = env.order[i, i].item(), env.order[i, 1 - i].item(), env.order[i, 2].item()
        assert min(speed.values()) > 0.1 and speed[current] > 0.5, "test set-up: the objects still slide after the step"
        assert abs(paid[i].item() + 3.0 * speed[other]) < 1e-4 * 3.0 * speed[other] + 1e-6
        assert abs(paid[i].item() + 3.0 * (speed[other] + speed[current])) > 1.0  # the current object is left out
        assert abs(paid[i].item() + 3.0 * (speed[other] + speed[inactive])) > 0.2  # and the inactive one
    env.reset()
    settled_term_is_zero_off_by_default_and_gated(env, "disturb")  # settled on the table: nothing slides


def test_arrive_pays_the_speed_of_the_current_object_near_its_slot():
    """Stage 2, every object slid across the table (MuJoCo's free-joint velocities set by hand). env 0: the current
    object (the first of the order) 5 cm from its slot; env 1: the same object 20 cm from it. The term, read after
    one step, is -lambda times the current object's speed as MuJoCo has it then in env 0 (the other objects' speeds,
    set larger, are not in it) and 0 in env 1, beyond the radius. At rest near its slot it is 0; off by default; the
    absolute reward refuses it."""
    from stack_env import ARRIVE_RADIUS
    env = StackEnv(2, 3, seed=6, active_objects=2, reward_scales={"arrive": 3.0})
    env.reset()
    m = env.model
    adr = {j: (int(m.joint(f"object{j}").qposadr[0]), int(m.joint(f"object{j}").dofadr[0])) for j in range(3)}
    slot = (0.55, 0.0, TABLE_TOP + HALF)
    for i, off in ((0, 0.05), (1, 0.20)):
        env.goal[i] = torch.tensor(slot)
        current = env.order[i, 0].item()
        others = [j for j in range(3) if j != current]
        put(env, i, {current: (slot[0] - off, slot[1], slot[2] + 1e-3), others[0]: (0.40, 0.28, slot[2] + 1e-3),
                     others[1]: (0.72, -0.28, slot[2] + 1e-3)})
        qvel = np.zeros(m.nv)
        qvel[adr[current][1]:adr[current][1] + 2] = (0.4, 0.1)
        for j in others:
            qvel[adr[j][1]:adr[j][1] + 2] = (0.0, 0.9)  # faster: would dominate if counted
        env.physics.reset(torch.tensor([i]), torch.from_numpy(env.physics._qpos[i].copy()[None]),
                          torch.from_numpy(qvel[None]), env.targets[i:i + 1].double())
    _, _, _, _, infos = env.step(torch.zeros(2, 9))
    paid = infos["reward_terms"]["arrive"]
    for i in range(2):
        d, current = env.physics.mjdata(i), env.order[i, 0].item()
        a, v = adr[current]
        speed = float(np.linalg.norm(d.qvel[v:v + 3]))
        dist = float(np.linalg.norm(d.qpos[a:a + 3] - np.array(slot)))
        assert speed > 0.2, "test set-up: the current object still slides after the step"
        if i == 0:
            assert dist < ARRIVE_RADIUS
            assert abs(paid[0].item() + 3.0 * speed) < 1e-4 * 3.0 * speed + 1e-6
        else:
            assert dist > ARRIVE_RADIUS and paid[1].item() == 0.0
    env.reset()
    for i in range(2):
        env.goal[i] = torch.tensor(slot)
        put(env, i, {env.order[i, 0].item(): (slot[0] - 0.05, slot[1], slot[2])})
    settled_term_is_zero_off_by_default_and_gated(env, "arrive")  # settled near its slot: nothing moves


def test_review_stages_put_a_fraction_of_the_envs_at_the_stages_before_and_never_in_evaluation():
    """--review-stages 0.25 at stage 3 with 16 envs: 4 envs at stages 1 and 2 in turn, 12 at stage 3; at stage 1 and
    without review (as --eval sets it) every env at the stage; a fraction of 1 or more is refused."""
    env = StackEnv(16, 3)
    args = ppo_stack.Args(review_stages=0.25)
    ppo_stack.set_stage(env, args, 3, review=True)
    assert env._pending_active.tolist() == [1, 2, 1, 2] + [3] * 12
    ppo_stack.set_stage(env, args, 1, review=True)
    assert env._pending_active.tolist() == [1] * 16
    ppo_stack.set_stage(env, args, 3)
    assert env._pending_active.tolist() == [3] * 16
    with pytest.raises(ValueError, match="--review-stages 1.0"):
        ppo_stack.validate(ppo_stack.Args(review_stages=1.0))


def test_progress_terms_pay_gamma_times_the_new_value_minus_the_old_and_the_rest_stay_as_they_are():
    """Two copies of the same episodes, dense_terms level and progress, the same actions: on every step after the
    first the progress env pays gamma * level(t) - level(t - 1) in the distance, grasp, grip and let_go terms and
    exactly the level env's other terms; its first step pays 0 there; a step that ends in success pays
    -level(t - 1) (a terminal state's potential is 0)."""
    from stack_env import PROGRESS_TERMS
    kw = dict(seed=3, active_objects=1, air_goal_single=False, reward_scales={"grasp": 5.0, "grip": 5.0})
    level, progress = StackEnv(2, 3, **kw), StackEnv(2, 3, dense_terms="progress", gamma=0.9, **kw)
    level.reset(), progress.reset()
    gen = torch.Generator().manual_seed(0)
    previous = None
    for t in range(5):
        a = 2 * torch.rand(2, 9, generator=gen) - 1
        if t == 4:  # env 0's object put in its slot: success on this step
            for env in (level, progress):
                put(env, 0, {env.order[0, 0].item(): env.goal[0].double().numpy()})
        lv, pr = (env.step(a)[4]["reward_terms"] for env in (level, progress))
        for name in lv:
            if name not in PROGRESS_TERMS:
                assert torch.equal(lv[name], pr[name]), name
            elif t == 0:
                assert pr[name].tolist() == [0.0, 0.0], name
            else:
                expected = 0.9 * lv[name] - previous[name]
                if t == 4:
                    expected[0] = -previous[name][0]
                torch.testing.assert_close(pr[name], expected, atol=1e-5, rtol=0, msg=name)
        previous = lv
    assert lv["goal_achieved"][0] == 150.0 and lv["ee_to_box"].abs().max() > 0  # the set-up: success, terms paid
    with pytest.raises(ValueError, match="gamma"):
        StackEnv(1, 3, dense_terms="progress", gamma=0.0)


def test_progress_terms_can_pay_placed_and_let_go_objects_once_instead_of_every_step():
    """progress_terms with objects_on_target and released: the first object of the order is put in its slot with the
    hand far away (placed and let go), the other objects far off, and zero actions hold the state. The level env pays
    11 + 5 on every step; the progress env pays 0.9 * 16 on the step after the object arrives and (0.9 - 1) * 16 on
    every step it stays, so that holding a placed object earns nothing; the default terms are paid as before. A bad
    set of terms is refused, naming it."""
    from stack_env import PROGRESS_TERMS
    extra = PROGRESS_TERMS + ("objects_on_target", "released")
    kw = dict(seed=4, active_objects=2, reward_scales={"objects_on_target": 11.0, "released": 5.0})
    level = StackEnv(1, 3, dense_terms="progress", gamma=0.9, **kw)
    progress = StackEnv(1, 3, dense_terms="progress", gamma=0.9, progress_terms=extra, **kw)
    paid = {"level": [], "progress": []}
    for name, env in (("level", level), ("progress", progress)):
        env.reset()
        env.step(torch.zeros(1, 9))  # the first step: no potential measured before it
        slot = np.array([0.45, -0.2, TABLE_TOP + HALF])
        env.goal[0] = torch.tensor(slot, dtype=torch.float32)
        order = env.order[0].tolist()
        put(env, 0, {order[0]: slot, order[1]: (0.72, 0.28, TABLE_TOP + HALF + 1e-3),
                     order[2]: (0.72, -0.28, TABLE_TOP + HALF + 1e-3)})
        for _ in range(4):
            terms = env.step(torch.zeros(1, 9))[4]["reward_terms"]
            paid[name].append((terms["objects_on_target"] + terms["released"]).item())
    assert paid["level"] == pytest.approx([16.0] * 4, abs=1e-6)  # the set-up: placed and let go on every step
    assert paid["progress"] == pytest.approx([0.9 * 16.0] + [-0.1 * 16.0] * 3, abs=1e-4)
    assert progress._progress.sum() == len(PROGRESS_TERMS) + 2 and level._progress.sum() == len(PROGRESS_TERMS)
    for bad, message in ((("goal_achieved",), "paid once"), (("speed",), "not a reward term"),
                         (("grasp", "grasp"), "names a term twice"), ((), "at least one")):
        with pytest.raises(ValueError, match=message):
            StackEnv(1, 3, dense_terms="progress", progress_terms=bad)
    with pytest.raises(ValueError, match="dense_terms='level'"):
        StackEnv(1, 3, progress_terms=extra)
    with pytest.raises(ValueError, match="--progress-terms released with --dense-terms level"):
        ppo_stack.validate(ppo_stack.Args(progress_terms=("released",)))
    assert ppo_stack.Args().progress_terms == PROGRESS_TERMS  # the trainer's default is the environment's


def test_observe_current_state_appends_the_current_object_s_values_and_its_slot():
    """observe_current="state": the observation is the release's 64 values and 19 more: the current object's 13
    (position, quaternion, linear and angular velocity, as its own block), its position less the hand's and its tower
    slot (the goal, one cube height up per placed object) less its position, read from MuJoCo. env 0 has placed its
    first object (the current one is the second of its order), env 1 nothing. The first 64 values are the release's."""
    kw = dict(seed=6, active_objects=2, episode_length=20)
    env, plain = StackEnv(2, 3, observe_current="state", **kw), StackEnv(2, 3, **kw)
    assert (env.obs_dim, plain.obs_dim) == (64 + 19, 64)
    for e in (env, plain):
        e.reset()
        e.goal[0] = torch.tensor((0.45, -0.2, TABLE_TOP + HALF))
        put(e, 0, {e.order[0, 0].item(): (0.45, -0.2, TABLE_TOP + HALF)})
    for e in (env, plain):  # the step that achieves a sub-goal still observes the object before it (the release's)
        e.step(torch.zeros(2, 9))
    obs = env.step(torch.zeros(2, 9))[0].double().numpy()
    assert env.ever_placed[0].tolist() == [True, False, False] and not env.ever_placed[1].any()
    np.testing.assert_allclose(obs[:, :64], plain.step(torch.zeros(2, 9))[0].double().numpy(), atol=1e-6)
    assert obs[0, 63] == env.order[0, 1].item() and obs[1, 63] == env.order[1, 0].item()
    m = env.model
    for i, position in ((0, 1), (1, 0)):
        d, j = env.physics.mjdata(i), env.order[i, position].item()
        a = int(m.joint(f"object{j}").qposadr[0])
        block = obs[i, 64:77]
        np.testing.assert_allclose(block, obs[i, 21 + 13 * j:21 + 13 * (j + 1)], atol=1e-7)
        np.testing.assert_allclose(block[:7], d.qpos[a:a + 7], atol=1e-5)
        np.testing.assert_allclose(obs[i, 77:80], d.qpos[a:a + 3] - d.site("hand").xpos, atol=1e-5)
        slot = env.goal[i].double().numpy() + (0.0, 0.0, 2 * HALF * position)
        np.testing.assert_allclose(obs[i, 80:83], slot - d.qpos[a:a + 3], atol=1e-5)


def test_observe_slot_rise_max_caps_only_the_slot_height_of_an_object_above_the_tower_s_base():
    """slot_rise_max: with two objects placed (env 0, the current one the third of its order, on the table 12 cm
    below its slot) the appended slot height reads the cap, every other value as without it; with none placed (env
    1, the current one the tower's base) nothing changes; without observe_current="state" it is refused."""
    kw = dict(seed=6, active_objects=3, episode_length=20, observe_current="state")
    capped, plain = StackEnv(2, 3, slot_rise_max=0.065, **kw), StackEnv(2, 3, **kw)
    for e in (capped, plain):
        e.reset()
        e.goal[0] = torch.tensor((0.45, -0.2, TABLE_TOP + HALF))
        put(e, 0, {e.order[0, 0].item(): (0.45, -0.2, TABLE_TOP + HALF),
                   e.order[0, 1].item(): (0.45, -0.2, TABLE_TOP + 3 * HALF)})
    for e in (capped, plain):
        e.step(torch.zeros(2, 9))
    obs, ref = (e.step(torch.zeros(2, 9))[0].double().numpy() for e in (capped, plain))
    assert capped.ever_placed[0, :2].all() and not capped.ever_placed[1].any()
    assert ref[0, 82] > 0.1 and obs[0, 82] == pytest.approx(0.065)  # the third slot, 4 half-heights over the cube
    np.testing.assert_allclose(obs[0, :82], ref[0, :82], atol=1e-6)
    np.testing.assert_allclose(obs[1], ref[1], atol=1e-6)
    with pytest.raises(ValueError, match="slot_rise_max=0.065 is not allowed.*observe_current='state'"):
        StackEnv(1, 3, slot_rise_max=0.065)


def test_sub_goal_speed_counts_a_sub_goal_only_for_an_object_set_down_in_its_slot():
    """sub_goal_speed=0.05: env 0's first object rests in its slot: its sub-goal is achieved (bonus paid, the next
    object current); env 1's sits in its slot sliding at 0.5 m/s (MuJoCo's velocity, set by hand): in place (paid as on
    target) but no sub-goal; without the option env 1's counts; at stage 1 the same placements complete the tower
    and both count. The absolute reward refuses the option."""
    for active, speed, expected in ((2, 0.05, [1.0, 0.0]), (2, None, [1.0, 1.0]), (1, 0.05, [1.0, 1.0])):
        env = StackEnv(2, 3, seed=4, active_objects=active, sub_goal_speed=speed,
                       reward_scales={"sub_goal_bonus": 1.0})
        env.reset()
        m = env.model
        slot = (0.45, -0.2, TABLE_TOP + HALF)
        for i in range(2):
            env.goal[i] = torch.tensor(slot)
            first = env.order[i, 0].item()
            put(env, i, {first: slot})
            if i == 1:
                qvel = env.physics._qvel[i].copy()
                qvel[int(m.joint(f"object{first}").dofadr[0])] = 0.5  # sliding along x
                env.physics.reset(torch.tensor([i]), torch.from_numpy(env.physics._qpos[i:i + 1].copy()),
                                  torch.from_numpy(qvel[None]), env.targets[i:i + 1].double())
        _, _, terminated, _, infos = env.step(torch.zeros(2, 9))
        assert infos["reward_terms"]["objects_on_target"].tolist() == [1.0, 1.0]
        assert infos["reward_terms"]["sub_goal_bonus"].tolist() == expected, (active, speed)
        assert terminated.tolist() == [active == 1] * 2
        if active == 2:  # (at stage 1 both envs have restarted)
            assert env.ever_placed[:, 0].tolist() == [e > 0 for e in expected]
    with pytest.raises(ValueError, match="sub_goal_speed=0.1 is not allowed with the absolute reward"):
        StackEnv(1, 3, reward_mode="absolute", sub_goal_speed=0.1)


def test_the_episode_reads_the_speed_of_the_tower_s_last_object_set_down_or_passing_through():
    """Stage 1, the object in its slot: at rest in env 0, sliding at 0.5 m/s (set by hand) in env 1. By the paper's
    rule both steps succeed; the episode's top_speed is ~0 for env 0 and, for env 1, the speed MuJoCo gives after the
    same step in an env whose episode goes on (hold_last_sub_goal with sub_goal_speed holds the sliding one back)."""
    speeds = {}
    for hold in (False, True):
        env = StackEnv(2, 3, seed=4, active_objects=1, sub_goal_speed=0.05 if hold else None, hold_last_sub_goal=hold)
        env.reset()
        m = env.model
        slot = (0.45, -0.2, TABLE_TOP + HALF)
        for i in range(2):
            env.goal[i] = torch.tensor(slot)
            put(env, i, {env.order[i, 0].item(): slot})
        j = env.order[1, 0].item()
        qvel = env.physics._qvel[1].copy()
        qvel[int(m.joint(f"object{j}").dofadr[0])] = 0.5  # sliding along x
        env.physics.reset(torch.tensor([1]), torch.from_numpy(env.physics._qpos[1:2].copy()),
                          torch.from_numpy(qvel[None]), env.targets[1:2].double())
        _, _, terminated, _, infos = env.step(torch.zeros(2, 9))
        speeds[hold] = infos["episode"]["top_speed"]
        assert terminated.tolist() == [True, not hold]
        if hold:  # env 1 goes on: its object's speed after the step, from MuJoCo
            d = env.physics.mjdata(1)
            adr = int(m.joint(f"object{j}").dofadr[0])
            mujoco_speed = float(np.linalg.norm(d.qvel[adr:adr + 3]))
            assert 0.2 < mujoco_speed < 0.55, mujoco_speed
            assert abs(speeds[hold][1].item() - mujoco_speed) < 1e-4
    assert speeds[False][0].item() < 0.01 and speeds[True][0].item() < 0.01
    assert abs(speeds[False][1].item() - speeds[True][1].item()) < 1e-6


def finger_midpoint_over(env, i, j):
    """How far the finger bodies' midpoint stands above object j's centre in env i, from MuJoCo."""
    d = env.physics.mjdata(i)
    return 0.5 * (d.body("left_finger").xpos[2] + d.body("right_finger").xpos[2]) - d.body(f"object{j}").xpos[2]


def test_sub_goal_clear_counts_a_sub_goal_only_once_the_hand_is_lifted_clear_of_the_object():
    """The first object rests in its slot, the hand near its start pose; its height under the finger midpoint after
    one step, h, read from MuJoCo. sub_goal_clear just below h: the sub-goal counts (bonus, next object current); just above h:
    on target but no sub-goal, the first object stays current; at stage 1 the same placement completes the tower,
    and its sub-goal counts at any height. The absolute reward refuses the option."""
    probe = StackEnv(1, 3, seed=4, active_objects=2)
    probe.reset()
    first = probe.order[0, 0].item()
    slot = (0.45, -0.2, TABLE_TOP + HALF)
    probe.goal[0] = torch.tensor(slot)
    put(probe, 0, {first: slot})
    probe.step(torch.zeros(1, 9))  # the same step as below, without the option
    h = finger_midpoint_over(probe, 0, first)
    assert 0.1 < h < 0.5, h  # the hand near its start pose, well above the cube
    for active, clear, counted in ((2, h - 0.01, True), (2, h + 0.01, False), (1, h + 0.01, True), (2, None, True)):
        env = StackEnv(1, 3, seed=4, active_objects=active, sub_goal_clear=clear, reward_scales={"sub_goal_bonus": 1.0})
        env.reset()
        first = env.order[0, 0].item()
        env.goal[0] = torch.tensor(slot)
        put(env, 0, {first: slot})
        _, _, terminated, _, infos = env.step(torch.zeros(1, 9))
        assert infos["reward_terms"]["objects_on_target"].tolist() == [1.0]
        assert infos["reward_terms"]["sub_goal_bonus"].tolist() == [1.0 if counted else 0.0], (active, clear)
        assert terminated.tolist() == [active == 1]  # at stage 1 the env has restarted: nothing more to read
        if active == 2:
            assert abs(finger_midpoint_over(env, 0, first) - h) < 1e-6  # the same state as the probe's
            assert env.ever_placed[0, 0].item() is counted
            assert env._current_position(env._active_mask()).tolist() == [1 if counted else 0]
    with pytest.raises(ValueError, match="sub_goal_clear=0.09 is not allowed with the absolute reward"):
        StackEnv(1, 3, reward_mode="absolute", sub_goal_clear=0.09)
    with pytest.raises(ValueError, match=r"sub_goal_clear=0.0 is not allowed; use a height > 0 and <= 0.5"):
        StackEnv(1, 3, sub_goal_clear=0.0)


def test_let_go_held_pays_the_opening_on_a_placed_object_whose_sub_goal_is_held_back():
    """The first object rests in its slot, the hand near its start pose (h above it, read from MuJoCo), the finger
    targets set to a known opening. With sub_goal_clear above h the sub-goal is held back: let_go_held pays
    let_go's scale times the targets' opening fraction, without it let_go pays 0. With sub_goal_clear below h the
    sub-goal counts on this step and neither pays yet (the step's current object was the placed one, not let go
    after a sub-goal). Without a rule the option is refused."""
    probe = StackEnv(1, 3, seed=4, active_objects=2)
    probe.reset()
    slot = (0.45, -0.2, TABLE_TOP + HALF)
    probe.goal[0] = torch.tensor(slot)
    put(probe, 0, {probe.order[0, 0].item(): slot})
    probe.step(torch.zeros(1, 9))
    h = finger_midpoint_over(probe, 0, probe.order[0, 0].item())
    for clear, held, paid in ((h + 0.01, True, True), (h + 0.01, False, False), (h - 0.01, True, False)):
        env = StackEnv(1, 3, seed=4, active_objects=2, sub_goal_clear=clear, let_go_held=held,
                       reward_scales={"let_go": 3.0})
        env.reset()
        env.goal[0] = torch.tensor(slot)
        put(env, 0, {env.order[0, 0].item(): slot})
        _, _, _, _, infos = env.step(torch.zeros(1, 9))
        opening = float(env.targets[0, 7:].sum() / env._open_gap)  # zero actions: the targets after the step
        assert 0.3 < opening <= 1.0, opening
        assert infos["reward_terms"]["objects_on_target"].tolist() == [1.0]
        assert env.ever_placed[0, 0].item() == bool(clear < h)
        expected = 3.0 * opening if paid else 0.0
        assert abs(infos["reward_terms"]["let_go"][0].item() - expected) < 1e-5, (clear, held)
    with pytest.raises(ValueError, match="let_go_held=True is not allowed without sub_goal_speed or sub_goal_clear"):
        StackEnv(1, 3, let_go_held=True)


def test_hold_last_sub_goal_ends_the_episode_only_once_the_last_object_is_let_go():
    """The tower's objects rest in their slots (at stage 1 the first object; at stage 2 the second on the first), the
    hand near its start pose, h above the top object's centre after one step (read from MuJoCo). With
    hold_last_sub_goal and sub_goal_clear above h the step does not end the episode: the top object is on target, its
    sub-goal and the goal-achieved term unpaid, and it stays current; at stage 2 the first object's sub-goal, clear
    by the cube's 6 cm more, counts. With sub_goal_clear below h, or without the option, the step succeeds and the
    last sub-goal is paid. A stage-1 goal in the air keeps the paper's rule. Without a sub-goal rule the option is
    refused."""
    slot = (0.45, -0.2, TABLE_TOP + HALF)
    above = (0.45, -0.2, TABLE_TOP + 3 * HALF)

    def placed(active, **kw):
        env = StackEnv(1, 3, seed=4, active_objects=active, reward_scales={"sub_goal_bonus": 1.0}, **kw)
        env.reset()
        env.goal[0] = torch.tensor(slot)
        order = env.order[0].tolist()
        put(env, 0, {order[0]: slot} if active == 1 else {order[0]: slot, order[1]: above})
        return env, order[active - 1]

    for active in (1, 2):
        probe, top = placed(active)
        _, _, terminated, _, _ = probe.step(torch.zeros(1, 9))
        assert terminated.tolist() == [True]  # the paper's rule: placing the tower's last object succeeds
        env, top = placed(active, sub_goal_clear=0.5)  # no hold: the step succeeds at any height
        _, _, terminated, _, infos = env.step(torch.zeros(1, 9))
        assert terminated.tolist() == [True] and infos["reward_terms"]["sub_goal_bonus"].item() == active
        # h, the hand's height over the top object after the same step, with the option and an unreachable rule
        env, top = placed(active, sub_goal_clear=0.5, hold_last_sub_goal=True)
        _, _, terminated, truncated, infos = env.step(torch.zeros(1, 9))
        h = finger_midpoint_over(env, 0, top)
        assert 0.1 < h < 0.3, h
        assert terminated.tolist() == [False] and truncated.tolist() == [False]
        assert infos["reward_terms"]["goal_achieved"].item() == 0.0
        for clear, ends in ((h + 0.01, False), (h - 0.01, True)):
            env, top = placed(active, sub_goal_clear=clear, hold_last_sub_goal=True)
            _, _, terminated, _, infos = env.step(torch.zeros(1, 9))
            assert infos["reward_terms"]["objects_on_target"].item() == active, (active, clear)
            assert terminated.tolist() == [ends], (active, clear)
            assert (infos["reward_terms"]["goal_achieved"].item() > 0) is ends
            assert infos["reward_terms"]["sub_goal_bonus"].item() == (active if ends else active - 1), (active, clear)
            if not ends:
                assert abs(finger_midpoint_over(env, 0, top) - h) < 1e-6  # the same state as above
                assert env.ever_placed[0, :active].tolist() == [True] * (active - 1) + [False]
                assert env._current_position(env._active_mask()).tolist() == [active - 1]
    # a stage-1 goal in the air (the release's, up to 0.45 m), where no object can be let go and stay in its slot:
    # the object held there, falling from it, keeps the paper's rule, while 3 cm lower the rule holds it back
    for z, ends in ((TABLE_TOP + HALF + 0.2, True), (TABLE_TOP + HALF + 0.02, False)):
        env = StackEnv(1, 3, seed=4, active_objects=1, sub_goal_speed=0.05, hold_last_sub_goal=True)
        env.reset()
        env.goal[0] = torch.tensor((0.45, -0.2, z))
        put(env, 0, {env.order[0, 0].item(): (0.45, -0.2, z)})
        _, _, terminated, _, infos = env.step(torch.zeros(1, 9))
        assert infos["reward_terms"]["objects_on_target"].item() == 1.0, z
        assert terminated.tolist() == [ends], z
    with pytest.raises(ValueError, match="hold_last_sub_goal=True is not allowed without sub_goal_speed or sub_goal_clear"):
        StackEnv(1, 3, hold_last_sub_goal=True)


def test_start_near_goal_puts_the_second_object_of_the_order_near_the_goal_on_a_free_cell():
    """start_near_goal: at stage >= 2 the chosen starts have the second object of the order on a grid cell within
    20 cm (xy) of the goal, drawn among those cells (not always the nearest), every object on a cell of its own; the
    other starts are drawn as the release draws them (the second object as often far as near), stage 1 never chosen,
    and the chosen ones count as not begun normally. Positions are read from MuJoCo's state."""
    cells = np.array([(x, y) for x in np.linspace(0.35, 0.75, 5) for y in np.linspace(-0.3, 0.3, 5)])
    n = 64
    env = StackEnv(n, 3, seed=3, start_near_goal=0.5, air_goal_single=False)
    env.set_active_objects([2] * 40 + [3] * 16 + [1] * 8)
    m = env.model
    adr = [int(m.joint(f"object{j}").qposadr[0]) for j in range(3)]
    chosen = normal_near = normal = nearest = 0
    for _ in range(8):
        env.reset()
        for i in range(n):
            xy = np.array([env.physics.mjdata(i).qpos[a:a + 2] for a in adr])
            cell = [int(np.argmin(np.linalg.norm(cells - p, axis=1))) for p in xy]
            assert np.allclose(cells[cell], xy, atol=1e-6) and len(set(cell)) == 3, (i, xy)
            second = xy[int(env.order[i, 1])]
            dist = np.linalg.norm(second - env.goal[i, :2].double().numpy())
            if bool(env.from_start_state[i]):
                assert i < 56 and dist < 0.2, (i, dist)
                chosen += 1
                to_goal = np.linalg.norm(cells - env.goal[i, :2].double().numpy(), axis=1)
                nearest += bool(cell[int(env.order[i, 1])] == int(np.argmin(to_goal)))
            elif i < 56:
                normal, normal_near = normal + 1, normal_near + bool(dist < 0.2)
    assert 0.4 < chosen / (8 * 56) < 0.6 and nearest < 0.7 * chosen, (chosen, nearest)
    assert 0.15 < normal_near / normal < 0.5, (normal_near, normal)  # the release's draw: mostly farther
    with pytest.raises(ValueError, match="start_near_goal=1.0 is not allowed; use a fraction >= 0 and < 1"):
        StackEnv(1, 3, start_near_goal=1.0)


def test_an_evaluation_draws_every_start_normally():
    """--eval builds its environment with no start-state option and with the paper's success rule (no
    hold_last_sub_goal), whatever the settings it was given hold."""
    import dataclasses

    import ppo_eval
    seen = []

    class Built(Exception):
        pass

    def env_fn(args, **kwargs):
        seen.append((args.start_snapshots, args.start_placed, args.start_near_goal, args.hold_last_sub_goal))
        raise Built

    args = dataclasses.replace(ppo_stack.Args(), eval="checkpoints/stage2_tower_seed1_last.pt", start_snapshots=0.3,
                               start_placed=0.2, start_near_goal=0.5, sub_goal_clear=0.09, hold_last_sub_goal=True)
    with pytest.raises(Built):
        ppo_eval.load_policy(args, env_fn)
    assert seen == [(0.0, 0.0, 0.0, False)]
