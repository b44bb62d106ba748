# ruff: noqa: E501  (the table of bad files: one case a line)
"""URDF files as published (tuning.urdf's tree reader): fixed frames on both sides of the chain,
a gripper whose second finger mimics the first, locked joints, the elements the model does not
use, the ``plant`` options of a config, the effort and speed limits, the plants compared by what
they are, and one line for each kind of bad input.

The merge is checked against tests/data/gripper_arm_merged.urdf, the test robot merged by hand
(its comment shows the sums); the dynamics against MuJoCo in tests/test_urdf_mujoco.py.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from tuning import config, gainset, plants, urdf
from tuning.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
GRIPPER = DATA / "gripper_arm.urdf"
MERGED = DATA / "gripper_arm_merged.urdf"
ARM7 = ROOT / "robots" / "arm7.urdf"
ARM7_JOINTS = [f"joint_a{i}" for i in range(1, 8)]


def reduced(path, **opts):
    return urdf.reduce(urdf.read_model(path), urdf.options({"urdf": str(path), **opts}))


def test_the_merge_equals_the_file_merged_by_hand():
    got = reduced(GRIPPER, joints=["j1", "j2", "j3"], lock={"finger_joint1": 0.02}, tool="tool0")
    want = reduced(MERGED, tool="tool0")
    for a, b in zip(got.chain.params, want.chain.params, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    for key in ("axes", "rotations", "translations", "lower", "upper", "velocity"):
        np.testing.assert_allclose(getattr(got.chain, key), getattr(want.chain, key), atol=1e-15)
    np.testing.assert_allclose(got.tip, want.tip, atol=1e-15)  # tool0, 0.32 m out on link3
    assert got.chain.names == ("j1", "j2", "j3")
    # the mimic finger follows: locked at 0.03 the two fingers stay symmetric about the hand
    wider = reduced(GRIPPER, joints=["j1", "j2", "j3"], lock={"finger_joint1": 0.03})
    assert abs(float(wider.chain.params.com[2][1])) < 1e-15
    assert float(wider.chain.params.inertia[2][0, 0]) > float(got.chain.params.inertia[2][0, 0])


def test_default_joints_lock_the_gripper_only_when_named():
    # every movable joint by default: the fingers are two actuated branches of the hand
    with pytest.raises(urdf.UrdfError) as e:
        reduced(ARM7)
    msg = str(e.value)
    assert "two actuated branches at link 'hand'" in msg and "'plant.joints'" in msg
    r = reduced(ARM7, joints=ARM7_JOINTS, tool="tool0")
    assert r.chain.dof == 7 and r.options.lock == (("finger_joint1", 0.0),)
    # the fixed base (world, base_link, base, media_flange) is not in the model; the cable
    # guide on link_3 and the hand, fingers and frames on link_7 are merged
    assert float(np.sum(r.chain.params.mass)) == pytest.approx(
        4 + 4 + 3 + 0.25 + 2.7 + 1.7 + 1.8 + 0.3 + 0.73 + 2 * 0.015
    )
    # a chain with fixed frames on both sides and no gripper needs no joints
    plain = reduced(DATA / "gripper_arm_merged.urdf")
    assert plain.chain.names == ("j1", "j2", "j3") and plain.options.tool == "tool0"


@pytest.mark.expensive  # 3 s: builds the 7-joint arm's spec
def test_notes_list_what_the_model_does_not_use_once(capsys):
    spec = plants.get({"urdf": str(ARM7), "joints": ARM7_JOINTS})
    (unused,) = [n for n in spec.notes if "not in the model" in n]
    for words in ("<transmission> x3", "<gazebo> x2", "<safety_controller>", "<calibration>",
                  "Coulomb friction x7"):  # fmt: skip
        assert words in unused
    urdf._PRINTED.clear()
    urdf.print_notes(spec)
    urdf.print_notes(spec)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == len(spec.notes) == 2 and all(line.startswith("note: ") for line in err)
    assert "the payload is 0 to" in err[1] and "'plant.payload'" in err[1]


def test_inertias_are_checked_where_they_move(tmp_path):
    # a published file's oddities: an inertia that is not positive definite on the fixed base
    # (it never moves, so it is not in the model) and one that breaks the triangle inequality
    # on a moving link (no real body has it, yet the mass matrix stays positive definite)
    odd = _edit(G, 'ixx="0.02" ixy="0"', 'ixx="0.02" ixy="0.05"')  # base_link: not definite
    odd = _edit(odd, 'izz="0.004"', 'izz="0.03"')  # link1: 0.01 + 0.01 < 0.03
    path = tmp_path / "odd.urdf"
    path.write_text(odd)
    r = reduced(path, **KEEP)
    plain = reduced(GRIPPER, **KEEP)
    np.testing.assert_array_equal(r.chain.params.mass, plain.chain.params.mass)
    izz = plain.chain.params.inertia[0][2, 2] + 0.026
    assert r.chain.params.inertia[0][2, 2] == pytest.approx(izz, rel=1e-14)
    (note,) = [n for n in r.notes if "triangle" in n]
    assert "of link 'link1' break the triangle inequality" in note and "used as written" in note
    assert not [n for n in plain.notes if "triangle" in n]


def test_gazebo_limits_of_1e16_read_as_none(tmp_path):
    # files converted from Gazebo's SDF write -1e16 and 1e16 for a joint without limits
    path = tmp_path / "gazebo.urdf"
    path.write_text(
        _edit(G, 'lower="-2.0" upper="2.0" effort="150"', 'lower="-1e16" upper="1e16" effort="150"')
    )
    r = reduced(path, **KEEP)
    assert r.chain.lower[1] == -np.inf and r.chain.upper[1] == np.inf
    np.testing.assert_array_equal(
        r.chain.lower[[0, 2]], reduced(GRIPPER, **KEEP).chain.lower[[0, 2]]
    )
    (unused,) = [n for n in r.notes if "not in the model" in n]
    assert "position limits beyond 1e+09 (read as none)" in unused


def test_config_keys_and_limits():
    ref = {"urdf": str(ARM7), "joints": ARM7_JOINTS, "tool": "tool0", "payload": [0, 7]}
    cfg = config.load(overrides={"plant": ref})
    rec = cfg.to_dict()["plant"]
    assert list(rec) == ["urdf", "sha256", "joints", "lock", "gravity", "tool", "payload"]
    assert rec["joints"] == ARM7_JOINTS and rec["lock"] == {"finger_joint1": 0.0}
    assert rec["payload"] == {"mass": [0.0, 7.0], "com": [0.0, 0.0, 0.0]}
    assert rec["gravity"] == [0.0, 0.0, -9.81] and len(rec["sha256"]) == 64
    # the effort limits are the default actuator limit, an explicit one wins
    assert cfg.actuator.limit == (320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0)
    mine = config.load(overrides={"plant": ref, "actuator": {"limit": [1.0] * 7}})
    assert mine.actuator.limit == (1.0,) * 7
    assert config.load(overrides={"plant": ref, "actuator": {"limit": None}}).actuator.limit is None
    # the payload range is the distribution's default; each joint's constant load (the 0 Hz
    # harmonic) is a tenth of its own torque scale, which spans orders of magnitude here
    d = config.distribution(cfg)
    assert (d.params.payload.low, d.params.payload.high) == (0.0, 7.0)
    load = np.asarray(d.centre.disturbance.amplitude)[:, 0]
    assert np.all(load > 0) and load.max() / load.min() > 100
    # the recorded form loads back as the same config, and so does a spelling of the same path
    assert config.load(None, cfg.to_dict()) == cfg
    # speed and position limits are the plant's valid region, named by violation
    spec = plants.get(cfg.plant)
    x = np.zeros(14)
    assert not bool(spec.plant.out_of_range(x))
    x[7] = 1.4  # joint_a4's speed, beyond its 1.309 rad/s
    assert bool(spec.plant.out_of_range(x))
    line = spec.violation([0.0, 0.25], np.stack([np.zeros(14), x]))
    assert "joint 'joint_a4'" in line and "speed 1.4 rad/s" in line and "t = 0.25 s" in line
    assert "1.309 rad/s" in line and "\n" not in line
    assert spec.violation([0.0], np.zeros((1, 14))) is None
    # the default reference stays inside: amplitude times 2 pi f at most half the speed limit
    ref_ = spec.scenario().reference
    peak = np.asarray(ref_.amplitude) * 2 * np.pi * np.asarray(ref_.frequency)
    assert np.all(peak <= 0.5 * np.array([1.4835, 1.4835, 1.7453, 1.309, 2.2689, 2.3562, 2.3562]))


def test_gravity_and_the_tool_change_the_model():
    ref = {"urdf": str(MERGED)}
    up = plants.get({**ref, "gravity": [0.0, 0.0, 9.81]})
    down = plants.get(ref)
    assert up is not down and float(up.nominal.m1) == float(down.nominal.m1)
    at_tool = urdf.reduce(urdf.read_model(MERGED), urdf.options({**ref, "tool": "link3"}))
    np.testing.assert_allclose(at_tool.tip, [0, 0, 0])  # link3's own origin


@pytest.mark.expensive  # 5 s: builds planar3 under four sets of options and reads a gain file
def test_plants_are_compared_by_what_they_are(tmp_path):
    cwd = os.getcwd()
    try:
        os.chdir(ROOT)
        a, b = {"urdf": "robots/planar3.urdf"}, {"urdf": "./robots/planar3.urdf"}
        assert plants.same(a, b) and plants.same(a, {"urdf": str(ROOT / "robots/planar3.urdf")})
        assert not plants.same(a, {"urdf": "robots/planar3.urdf", "joints": ["shoulder"]})
        assert not plants.same(a, "two_link") and plants.same("arm", "arm")
        # the recorded hash: the same path with other contents is another robot
        rec = config.load(overrides={"plant": a}).to_dict()["plant"]
        assert plants.same(rec, b)
        assert not plants.same({**rec, "sha256": "0" * 64}, b)
        # the shipped gain file (the old form, no hash) against a config's spelling
        path = ROOT / "results" / "tuned_urdf_planar3.json"
        controller, *_ = gainset.read(path, expect_plant=b)
        assert controller == "dob"
        other = tmp_path / "other.urdf"
        other.write_text((ROOT / "robots/planar3.urdf").read_text())
        with pytest.raises(gainset.GainSetError) as e:
            gainset.read(path, expect_plant={"urdf": str(other)})
        msg = str(e.value)
        assert "FrozenDict" not in msg and "\n" not in msg
        assert "the URDF robot at robots/planar3.urdf" in msg and str(other) in msg
    finally:
        os.chdir(cwd)


def test_a_changed_file_is_refused_where_its_hash_is_recorded(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(MERGED.read_text())
    rec = config.load(overrides={"plant": {"urdf": str(path)}}).to_dict()["plant"]
    path.write_text(MERGED.read_text().replace('value="1.5"', 'value="1.7"'))
    with pytest.raises(UserError, match=r"plant.sha256.*has changed since it was recorded"):
        config.load(overrides={"plant": rec})


# ------------------------------------------------------------------ one line per bad input


def _edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


G = GRIPPER.read_text()
KEEP = {"joints": ["j1", "j2", "j3"]}
FILES = {
    "non-finite inertia": (_edit(G, 'ixx="0.003"', 'ixx="nan"'), {}, "link 'link3' inertial inertia ixx"),
    "overflowing number": (_edit(G, 'xyz="0 0 0.3"', 'xyz="0 0 1e999"'), {}, "joint 'j3' origin xyz"),
    "huge number": (_edit(G, 'value="1.5"', 'value="1e300"'), {}, "beyond 1e+09"),
    "not positive definite": (
        _edit(G, 'ixx="0.003" ixy="0"', 'ixx="0.003" ixy="0.01"'), KEEP,
        "link 'link3' inertial inertia: not positive definite",
    ),
    "not positive definite, merged": (
        _edit(G, 'ixx="0.001" ixy="0"', 'ixx="0.001" ixy="0.01"'), KEEP,
        "link 'hand' inertial inertia: not positive definite",
    ),
    "zero axis": (_edit(G, '<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'), {}, "axis xyz has zero length"),
    "overflowing axis": (
        _edit(G, '<axis xyz="0 1 0"/>', '<axis xyz="1e200 1e200 0"/>'), {}, "beyond 1e+09",
    ),
    "two joints, one name": (_edit(G, 'name="j3"', 'name="j2"'), {}, "joint 'j2' is defined twice"),
    "two links, one name": (
        _edit(G, '<link name="camera">', '<link name="link2">'), {}, "link 'link2' is defined twice",
    ),
    "mimic cycle": (
        _edit(G, 'effort="20" velocity="0.2"/><dynamics',
              'effort="20" velocity="0.2"/><mimic joint="finger_joint2"/><dynamics'), {},
        "mimic cycle",
    ),
    "mimic of an unknown joint": (
        _edit(G, 'mimic joint="finger_joint1"', 'mimic joint="thumb"'), {}, "unknown joint 'thumb'",
    ),
    "joints entry naming no joint": (G, {"joints": ["j1", "j9"]}, "'plant.joints' names no joint 'j9'"),
    "joints off one path": (G, {"joints": ["j3", "j1"]}, "not in order on one path"),
    "kept mimic joint": (G, {"joints": ["j1", "finger_joint2"]}, "which mimics 'finger_joint1'"),
    "kept master of a locked mimic": (
        G, {"joints": ["j1", "j2", "j3", "finger_joint1"]}, "a locked joint cannot follow",
    ),
    "lock outside the limits": (
        G, {**KEEP, "lock": {"finger_joint1": 0.05}},
        "'plant.lock.finger_joint1' = 0.05 is outside its limits [0, 0.04]",
    ),
    "lock of a kept joint": (G, {**KEEP, "lock": {"j2": 0.1}}, "names 'j2', a kept joint"),
    "lock of no joint": (G, {**KEEP, "lock": {"j7": 0.1}}, "'plant.lock' names no joint 'j7'"),
    "payload link off the chain": (
        G, {**KEEP, "tool": "camera"}, "'plant.tool' 'camera' is not on the chain's last body",
    ),
    "payload link unknown": (G, {**KEEP, "tool": "gripper"}, "'plant.tool' names no link"),
    "two actuated branches": (G, {}, "two actuated branches at link 'hand'"),
}  # fmt: skip
OPTIONS = {
    "gravity of two numbers": ({"gravity": [0, 0]}, "'plant.gravity' must be 3 numbers"),
    "non-finite gravity": ({"gravity": [0, 0, float("nan")]}, "'plant.gravity'[2]"),
    "empty joints": ({"joints": []}, "'plant.joints' must be a non-empty list"),
    "joint named twice": ({"joints": ["j1", "j1"]}, "names joint 'j1' twice"),
    "negative payload": ({"payload": [-1, 2]}, "'plant.payload' must be a range 0 <= low"),
    "payload com": ({"payload": {"mass": 1, "com": [0, 0]}}, "'plant.payload.com' must be 3"),
    "unknown key": ({"joint": ["j1"]}, "unknown config key 'plant.joint'"),
    "bad hash": ({"sha256": "abc"}, "'plant.sha256' must be 64"),
}


@pytest.mark.parametrize("case", sorted(FILES) + sorted(OPTIONS))
def test_bad_input_is_one_line_and_nothing_is_written(case, tmp_path):
    text, opts, words = (
        FILES[case] if case in FILES else (G, {**KEEP, **OPTIONS[case][0]}, OPTIONS[case][1])
    )
    path = tmp_path / "robot.urdf"
    path.write_text(text)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(
        json.dumps({"plant": {"urdf": str(path), **opts}, "simulation": {"horizon": 0.01}})
    )
    out = tmp_path / "gains.json"
    err = io.StringIO()
    from tuning import cli

    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(["tune", "--config", str(cfg), "--out", str(out)])
    lines = err.getvalue().strip().splitlines()
    assert code == 2 and not out.exists(), lines
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    assert words in lines[0], lines[0]
    if case in FILES:  # a problem of the file names the file
        assert str(path) in lines[0], lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.json", "robot.urdf"]


def test_the_plant_keys_are_in_the_table_of_keys():
    from tuning import schema

    table = schema.markdown()
    for key in ("urdf", "sha256", "joints", "lock", "gravity", "tool", "payload"):
        assert re.search(rf"\| `plant\.{key}` \|", table), key
