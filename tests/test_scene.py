"""Tests of franka_scene.xml and stack_env.build_model: the scene file on its own, the MjSpec variants,
and a resting tower (plain mujoco.MjData and mj_step)."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest

import stack_env
from stack_env import build_model

SCENE = stack_env.SCENE_XML
CUBE = 0.06
# Franka Emika Panda datasheet joint limits (rad; fingers m, 0 to 0.04 per finger).
PANDA_LIMITS = {
    "joint1": (-2.8973, 2.8973), "joint2": (-1.7628, 1.7628), "joint3": (-2.8973, 2.8973),
    "joint4": (-3.0718, -0.0698), "joint5": (-2.8973, 2.8973), "joint6": (-0.0175, 3.7525),
    "joint7": (-2.8973, 2.8973), "finger_joint1": (0.0, 0.04), "finger_joint2": (0.0, 0.04),
}
Q_HOME = [0.1, 0.348, -0.103, -1.95, 0.0, 2.26, 0.785398, 0.024, 0.024]  # docs/reference.md "Robot start"
# docs/reference.md "tetrominoes": unit-cube cells, compared up to rotation and reflection
PIECES = {"L": {(0, 0), (1, 0), (2, 0), (2, 1)}, "T": {(0, 0), (1, 0), (2, 0), (1, 1)},
          "I": {(0, 0), (1, 0), (2, 0), (3, 0)}}


@pytest.fixture(scope="module")
def scene():
    return mujoco.MjModel.from_xml_path(str(SCENE))


def test_scene_loads_alone_with_the_panda(scene):
    m = scene
    assert m.nu == 9
    for name, (lo, hi) in PANDA_LIMITS.items():
        j = m.joint(name)
        expected_type = mujoco.mjtJoint.mjJNT_SLIDE if name.startswith("finger") else mujoco.mjtJoint.mjJNT_HINGE
        assert int(j.type[0]) == int(expected_type), name
        assert m.jnt_limited[j.id], name
        np.testing.assert_allclose(j.range, (lo, hi), atol=1e-4, err_msg=name)
    # one position actuator per robot joint, the arm with the release's drive (stiffness 400, damping 80)
    driven = [m.joint(int(m.actuator(i).trnid[0])).name for i in range(m.nu)]
    assert sorted(driven) == sorted(PANDA_LIMITS)
    for i in range(m.nu):
        a = m.actuator(i)
        assert a.gainprm[0] > 0 and a.biasprm[1] == -a.gainprm[0], a.name  # a position servo
        if driven[i].startswith("joint"):
            assert a.gainprm[0] == pytest.approx(400) and a.biasprm[2] == pytest.approx(-80), a.name
    for cam in ("front", "side"):
        m.camera(cam)  # raises KeyError if missing
    goal = m.body("goal").id
    goal_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == goal]
    assert goal_geoms and all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in goal_geoms)
    np.testing.assert_allclose(m.key("home").qpos[:9], Q_HOME, atol=1e-6)


def test_scene_table_robot_base_and_cubes_as_referenced(scene):
    m = scene
    np.testing.assert_allclose(m.geom("table").size, (0.44, 0.5, 0.075), atol=1e-9)
    np.testing.assert_allclose(m.geom("table").pos, (0.55, 0.0, 0.075), atol=1e-9)
    np.testing.assert_allclose(m.body("link0").pos, (0.0, 0.0, 0.15), atol=1e-9)
    for j in range(3):
        np.testing.assert_allclose(m.geom(f"object{j}").size, (CUBE / 2,) * 3, atol=1e-9)
        assert int(m.joint(f"object{j}").type[0]) == int(mujoco.mjtJoint.mjJNT_FREE)


def _collide(m, a, b):
    return bool((m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a]))


def _object_geoms(m, j):
    body = m.body(f"object{j}").id
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] == body]


@pytest.mark.parametrize("K", range(1, 7))
def test_build_model_with_one_to_six_cubes(K):
    m = build_model(K)
    assert m.nu == 9 and m.nq == 9 + 7 * K and m.nv == 9 + 6 * K
    assert sum(int(t) == int(mujoco.mjtJoint.mjJNT_FREE) for t in m.jnt_type) == K
    with pytest.raises(KeyError):
        m.body(f"object{K}")
    table, pad = m.geom("table").id, m.geom("left_pad").id
    geoms = [_object_geoms(m, j) for j in range(K)]
    for j, gs in enumerate(geoms):
        assert len(gs) == 1
        np.testing.assert_allclose(m.geom_size[gs[0]], (CUBE / 2,) * 3, atol=1e-12)
        assert _collide(m, gs[0], table) and _collide(m, gs[0], pad)
    for a, b in itertools.combinations(geoms, 2):
        assert _collide(m, a[0], b[0])  # objects stack on each other
    # the objects of the default build rest apart on the table
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    obj_contacts = [c for c in d.contact[:d.ncon]
                    if m.geom_bodyid[c.geom1] != m.geom_bodyid[c.geom2]
                    and {m.body(int(m.geom_bodyid[g])).name[:6] for g in (c.geom1, c.geom2)} == {"object"}]
    assert not obj_contacts


def _canonical(cells):
    """A cell set up to translation, rotation and reflection."""
    forms = []
    for sx, sy, swap in itertools.product((1, -1), (1, -1), (False, True)):
        pts = [((y, x) if swap else (x, y)) for x, y in cells]
        pts = [(sx * x, sy * y) for x, y in pts]
        mx, my = min(p[0] for p in pts), min(p[1] for p in pts)
        forms.append(tuple(sorted((x - mx, y - my) for x, y in pts)))
    return min(forms)


@pytest.mark.parametrize("K", [3, 6])
def test_tetrominoes_have_the_cube_volume_and_the_l_t_i_shapes(K):
    m = build_model(K, "tetrominoes")
    cube_mass = build_model(1).body("object0").mass[0]
    names = []
    for j in range(K):
        gs = _object_geoms(m, j)
        assert all(int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX) for g in gs)
        volume = sum(8 * np.prod(m.geom_size[g]) for g in gs)
        assert volume == pytest.approx(CUBE ** 3, rel=1e-9)
        assert m.body(f"object{j}").mass[0] == pytest.approx(cube_mass, rel=1e-9)
        np.testing.assert_allclose(m.body(f"object{j}").ipos, 0.0, atol=1e-9)  # body origin = centre of mass
        unit = 2 * m.geom_size[gs[0], 0]
        xy = m.geom_pos[gs, :2] / unit
        xy -= xy.min(0)
        cells = [tuple(c) for c in np.round(xy).astype(int)]
        np.testing.assert_allclose(xy, cells, atol=1e-9)  # whole unit cubes, face to face
        assert np.abs(m.geom_pos[gs, 2]).max() < 1e-12  # lying flat
        shape = [n for n, c in PIECES.items() if _canonical(cells) == _canonical(c)]
        assert len(shape) == 1, cells
        names.append(shape[0])
    assert set(names) == {"L", "T", "I"}


def _tower_model_and_data(source):
    if source == "file":
        m = mujoco.MjModel.from_xml_path(str(SCENE))
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    else:
        m = build_model(3)
        d = mujoco.MjData(m)
        d.qpos[:9] = Q_HOME
        d.ctrl[:9] = Q_HOME
    return m, d


@pytest.mark.parametrize("source", ["file", "build_model"])
def test_three_cube_tower_stands_still_for_ten_seconds(source):
    m, d = _tower_model_and_data(source)
    base = np.array([0.5, 0.2, 0.15 + CUBE / 2])
    adr = [m.joint(f"object{j}").qposadr[0] for j in range(3)]
    for k, a in enumerate(adr):  # exactly on top of each other, faces touching
        d.qpos[a:a + 3] = base + (0, 0, k * CUBE)
        d.qpos[a + 3:a + 7] = (1, 0, 0, 0)
    mujoco.mj_forward(m, d)
    start = np.array([d.qpos[a:a + 7].copy() for a in adr])
    steps = int(round(10.0 / m.opt.timestep))
    mujoco.mj_step(m, d, steps)
    assert d.time == pytest.approx(10.0, abs=m.opt.timestep)
    end = np.array([d.qpos[a:a + 7] for a in adr])
    moved = np.linalg.norm(end[:, :3] - start[:, :3], axis=1)
    assert moved[2] < 0.005, moved  # the top cube
    assert moved.max() < 0.005, moved
    tilt = 2 * np.degrees(np.arccos(np.clip(np.abs(end[:, 3]), 0, 1)))  # rotation from upright
    assert tilt.max() < 2.0, tilt


def test_a_resting_cube_sleeps_and_wakes_when_another_lands_on_it():
    """Sleep is on in the scene: a cube at rest stops being simulated, and one dropped on it wakes it and
    comes to rest on top (MuJoCo wakes a sleeping body that an awake one touches)."""
    m = build_model(3)
    assert m.opt.enableflags & int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    d = mujoco.MjData(m)
    d.qpos[:9] = d.ctrl[:9] = Q_HOME
    a, b = (m.joint(f"object{j}").qposadr[0] for j in range(2))
    tree_a = m.body_treeid[m.body("object0").id]
    d.qpos[a:a + 7] = (0.5, 0.2, 0.15 + CUBE / 2, 1, 0, 0, 0)
    d.qpos[b:b + 7] = (0.5, -0.2, 0.15 + CUBE / 2, 1, 0, 0, 0)
    mujoco.mj_step(m, d, 240)  # 1 s
    assert d.tree_asleep[tree_a] >= 0
    d.qpos[b:b + 7] = (0.505, 0.2, 0.15 + 2.5 * CUBE, 1, 0, 0, 0)  # 3 cm above cube a's top
    dof_b = m.joint("object1").dofadr[0]
    d.qvel[dof_b:dof_b + 6] = 0
    woke = False
    for _ in range(480):  # 2 s
        mujoco.mj_step(m, d)
        woke |= d.tree_asleep[tree_a] < 0
    assert woke
    assert d.qpos[b + 2] == pytest.approx(0.15 + 1.5 * CUBE, abs=0.002)  # resting on cube a
    assert np.abs(d.qpos[a:a + 2] - (0.5, 0.2)).max() < 0.01
