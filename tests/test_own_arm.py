"""A user's own arm in one command (issue #31): URDF as a model source (models/urdf.py), what
a model states about its limits (models/inspection.py), `ncptc init` (tune/init.py), and the
chain `ncptc init` -> `ncptc excite` -> `ncptc run` on shipped and unshipped arms."""
import json
import math
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ncptc_jax.app import config
from ncptc_jax.cli import main
from ncptc_jax.models import arm, inspection, urdf
from ncptc_jax.tune import excite
from helpers import mujoco_reference

ROOT = Path(__file__).resolve().parents[1]
URDF_PATH = ROOT / "ncptc_jax" / "models" / "three_link.urdf"


# ----------------------------------------------------------------------------- the MJCF twin
def _ry(p):
    c, s = math.cos(p), math.sin(p)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _inertia(ixx, iyy, izz, ixy=0.0, ixz=0.0, iyz=0.0):
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def _full(I):
    return " ".join(repr(float(x)) for x in (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]))


def _vec(v):
    return " ".join(repr(float(x)) for x in v)


def three_link_mjcf() -> str:
    """The shipped three_link.urdf written as MJCF by hand, independently of MuJoCo's URDF
    compiler: URDF rpy (fixed-axis X, Y, Z: R = Rz Ry Rx) turned into quaternions and
    rotated inertias here, and the fixed tool link merged into the forearm by the parallel
    axis theorem."""
    # upper arm: inertial rotated by rpy (0, 0.05, 0)
    R = _ry(0.05)
    I_up = R @ _inertia(0.0025, 0.016, 0.0155, ixz=0.0003) @ R.T
    # forearm + tool (tool at 0.25 + 0.02 along x of the forearm frame)
    m1, c1, I1 = 0.9, np.array([0.12, 0, 0]), _inertia(0.0008, 0.0055, 0.0052)
    m2, c2, I2 = 0.3, np.array([0.27, 0, 0]), _inertia(0.0002, 0.0003, 0.0003)
    m = m1 + m2
    c = (m1 * c1 + m2 * c2) / m

    def shift(I, mass, d):
        return I + mass * (d @ d * np.eye(3) - np.outer(d, d))

    I_fore = shift(I1, m1, c1 - c) + shift(I2, m2, c2 - c)
    qe = (math.cos(0.1), 0.0, math.sin(0.1), 0.0)  # rpy (0, 0.2, 0) of the elbow joint
    I_tur = _inertia(0.006, 0.007, 0.004, ixy=0.0002, ixz=-0.0004, iyz=0.0001)
    return f"""<mujoco model="three_link_mjcf">
  <compiler angle="radian"/>
  <worldbody>
    <body name="turret" pos="0 0 0.15">
      <joint name="waist" type="hinge" axis="0 0 1" range="-2.8 2.8" damping="0.4" actuatorfrcrange="-40 40"/>
      <inertial pos="0.005 0 0.05" mass="2.0" fullinertia="{_full(I_tur)}"/>
      <body name="upper_arm" pos="0 0 0.1">
        <joint name="shoulder" type="hinge" axis="0 1 0" range="-1.9 1.9" damping="0.3" actuatorfrcrange="-60 60"/>
        <inertial pos="0.15 0 0.01" mass="1.8" fullinertia="{_full(I_up)}"/>
        <body name="forearm" pos="0.3 0 0" quat="{_vec(qe)}">
          <joint name="elbow" type="hinge" axis="0 1 0" range="-2.4 2.4" damping="0.15" actuatorfrcrange="-25 25"/>
          <inertial pos="{_vec(c)}" mass="{m!r}" fullinertia="{_full(I_fore)}"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def test_urdf_and_mjcf_forms_of_the_same_arm_give_the_same_base_regressor_and_torques():
    """The shipped URDF and its MJCF twin written by hand: the same base parameter set, the
    same base regressor and parameters to 1e-10 (float64), the same mj_inverse torques."""
    a_u = arm.load_arm("three_link")
    a_m = arm.load_arm(three_link_mjcf())
    assert a_u.n == a_m.n == 3 and a_u.m_full == a_m.m_full == 36
    assert [p.split(".")[0] for p in a_u.param_names_full[:30:10]] == ["turret", "upper_arm", "forearm"]
    np.testing.assert_array_equal(a_u.base_idx, a_m.base_idx)
    np.testing.assert_allclose(a_u.theta_full, a_m.theta_full, atol=1e-12)
    np.testing.assert_allclose(a_u.theta_base, a_m.theta_base, atol=1e-10)
    fu, fm = jax.jit(a_u.regressor), jax.jit(a_m.regressor)
    rng = np.random.default_rng(3)
    for _ in range(8):
        q, qd, v, acc = (rng.uniform(-2, 2, 3) for _ in range(4))
        args = tuple(jnp.asarray(x) for x in (q, qd, v, acc))
        np.testing.assert_allclose(fu(*args), fm(*args), atol=1e-10)
        tau_u, M_u, _ = mujoco_reference(a_u.xml, q, qd, acc)
        tau_m, M_m, _ = mujoco_reference(a_m.xml, q, qd, acc)
        np.testing.assert_allclose(tau_u, tau_m, atol=1e-10)
        np.testing.assert_allclose(M_u, M_m, atol=1e-12)


def test_urdf_arm_dynamics_against_mujoco_c():
    """The library's recursions on the URDF arm (regressor, base regressor, CRBA, RNEA, the
    split) against MuJoCo's C engine at random states, and v != qd against the Lagrangian
    oracle (the pattern of test_arm.py::test_recursive_dynamics_against_mujoco_c)."""
    a = arm.load_arm("three_link")
    th = jnp.asarray(a.theta_base)
    fY, fYb, fL = jax.jit(a.full_regressor), jax.jit(a.regressor), jax.jit(a.lagrangian_full_regressor)
    fH, fb, fS = jax.jit(a.mass_matrix), jax.jit(a.bias), jax.jit(a.full_split_regressor)
    rng = np.random.default_rng(11)
    for _ in range(10):
        q, qd, v, acc = (rng.uniform(-2, 2, a.n) for _ in range(4))
        tau, M, bias = mujoco_reference(a.xml, q, qd, acc)
        Q, QD, V, ACC = (jnp.asarray(x) for x in (q, qd, v, acc))
        np.testing.assert_allclose(fY(Q, QD, QD, ACC) @ a.theta_full, tau, atol=1e-10)
        np.testing.assert_allclose(fYb(Q, QD, QD, ACC) @ th, tau, atol=1e-10)
        np.testing.assert_allclose(fH(th, Q), M, atol=1e-10)
        np.testing.assert_allclose(fb(th, Q, QD), bias, atol=1e-10)
        np.testing.assert_allclose(fY(Q, QD, V, ACC), fL(Q, QD, V, ACC), atol=1e-10)
        Y1, _ = fS(Q, QD)
        np.testing.assert_allclose(Y1 @ a.theta_full, M @ qd, atol=1e-10)


# ----------------------------------------------------------------------------- URDF handling
def _link(name, mass, com=(0.0, 0.0, 0.0), I=(0.001, 0.001, 0.001), extra=""):
    return (f'<link name="{name}"><inertial><origin xyz="{com[0]} {com[1]} {com[2]}"/><mass value="{mass}"/>'
            f'<inertia ixx="{I[0]}" ixy="0" ixz="0" iyy="{I[1]}" iyz="0" izz="{I[2]}"/></inertial>{extra}</link>')


def _joint(name, typ, parent, child, xyz="0 0 0", axis="0 1 0", limit="", extra="", rpy="0 0 0"):
    return (f'<joint name="{name}" type="{typ}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{limit}{extra}</joint>')


def arm_c_urdf() -> str:
    """A 3-joint URDF arm that is not shipped: a continuous waist, two pitch joints with
    limits, a fixed end-effector; a package:// collision mesh on the base and a missing
    relative one on the end effector (both dropped with a warning), a package:// visual."""
    mesh = lambda f: f'<collision><geometry><mesh filename="{f}"/></geometry></collision>'
    vis = '<visual><geometry><mesh filename="package://arm_c/meshes/base.dae"/></geometry></visual>'
    return "<robot name=\"arm_c\">" + "".join([
        _link("base", 3.0, (0, 0, 0.04), (0.01, 0.01, 0.01), vis + mesh("package://arm_c/meshes/base.stl")),
        _link("l1", 2.2, (0.0, 0.01, 0.06), (0.008, 0.009, 0.005)),
        _link("l2", 1.1, (0.1, 0.0, 0.02), (0.0012, 0.0055, 0.005),
              '<collision><geometry><box size="0.2 0.04 0.04"/></geometry></collision>'),
        _link("l3", 0.45, (0.09, 0.0, 0.0), (0.0004, 0.0016, 0.0015)),
        _link("ee", 0.15, (0.02, 0.0, 0.0), (0.0001, 0.0001, 0.0001), mesh("meshes/ee.stl")),
        _joint("j1", "continuous", "base", "l1", "0 0 0.1", "0 0 1", '<limit effort="35" velocity="3"/>',
               '<dynamics damping="0.3"/>'),
        _joint("j2", "revolute", "l1", "l2", "0 0 0.12", "0 1 0", '<limit lower="-1.5" upper="1.8" effort="45" '
               'velocity="2"/>', '<dynamics damping="0.2"/>', rpy="0 0 0.3"),
        _joint("j3", "revolute", "l2", "l3", "0.22 0 0", "0 1 0", '<limit lower="-2.0" upper="2.0" effort="18" '
               'velocity="2.5"/>', '<dynamics damping="0.1"/>'),
        _joint("ee_joint", "fixed", "l3", "ee", "0.2 0 0"),
    ]) + "</robot>"


ARM_B_MJCF = """<mujoco model="arm_b">
  <compiler angle="radian"/>
  <default><joint type="hinge" damping="0.2" armature="0.02"/></default>
  <worldbody>
    <body name="column" pos="0 0 0.2">
      <joint name="yaw" axis="0 0 1" range="-2.5 2.5"/>
      <inertial pos="0.01 0 0.08" mass="2.6" diaginertia="0.012 0.011 0.006"/>
      <geom type="cylinder" size="0.05 0.08" pos="0 0 0.08"/>
      <body name="link_a" pos="0 0.04 0.16">
        <joint name="pitch_a" axis="0 1 0" range="-1.6 1.6"/>
        <inertial pos="0 0 0.14" quat="0.995 0.0998 0 0" mass="1.3" diaginertia="0.009 0.0088 0.0012"/>
        <body name="link_b" pos="0 -0.02 0.28">
          <joint name="pitch_b" axis="0 1 0" range="-2.2 2.2" damping="0.08" armature="0.01"/>
          <inertial pos="0.01 0 0.11" mass="0.55" diaginertia="0.0024 0.0024 0.0004"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="yaw" gear="50" ctrlrange="-0.6 0.6" ctrllimited="true"/>
    <position joint="pitch_a" kp="200" gear="1" forcerange="-50 50" forcelimited="true"/>
    <general joint="pitch_b" gear="20" forcerange="-1 1" forcelimited="true"/>
  </actuator>
  <keyframe><key name="home" qpos="0.3 0.4 -0.8"/></keyframe>
</mujoco>"""


def test_missing_collision_meshes_are_dropped_with_a_warning_naming_the_link(tmp_path, monkeypatch):
    p = tmp_path / "arm_c.urdf"
    p.write_text(arm_c_urdf())
    with pytest.warns(urdf.ModelWarning) as rec:
        m, text, name = arm.compile_model(str(p))
    msgs = [str(w.message) for w in rec]
    assert any(s.startswith("link 'base': collision mesh 'package://arm_c/meshes/base.stl' not found") for s in msgs)
    assert any(s.startswith("link 'ee': collision mesh 'meshes/ee.stl' not found") for s in msgs)
    assert name == "arm_c" and m.nv == 3 and m.nbody == 4  # base fused into the world, ee into l3
    assert m.ngeom == 1  # the box of l2; visuals and the missing meshes gone
    np.testing.assert_allclose(m.body_mass[1:], [2.2, 1.1, 0.45 + 0.15])  # inertials kept, ee merged
    assert "package://" not in text and "<visual" not in text
    # the prepared text compiles from anywhere (MJCFArm.xml feeds the MJX plant)
    monkeypatch.chdir("/")
    assert mujoco.MjModel.from_xml_string(text).nv == 3


def test_a_collision_mesh_that_exists_is_kept_by_absolute_path(tmp_path, monkeypatch):
    import struct

    (tmp_path / "meshes").mkdir()
    tris = [((0, 0, 0), (0.05, 0, 0), (0, 0.05, 0)), ((0, 0, 0), (0, 0.05, 0), (0, 0, 0.05)),
            ((0, 0, 0), (0, 0, 0.05), (0.05, 0, 0)), ((0.05, 0, 0), (0, 0.05, 0), (0, 0, 0.05))]
    with open(tmp_path / "meshes" / "ee.stl", "wb") as fh:
        fh.write(b"\0" * 80 + struct.pack("<I", len(tris)))
        for t in tris:
            fh.write(struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v) for v in t) + b"\0\0")
    p = tmp_path / "arm_c.urdf"
    p.write_text(arm_c_urdf())
    with pytest.warns(urdf.ModelWarning) as rec:
        m, text, _ = arm.compile_model(str(p))
    assert not any("link 'ee'" in str(w.message) for w in rec)  # present: kept
    assert m.nmesh == 1 and str((tmp_path / "meshes" / "ee.stl").resolve()) in text
    monkeypatch.chdir("/")
    assert mujoco.MjModel.from_xml_string(text).nmesh == 1


BAD_URDF = {
    "floating": (lambda s: s.replace('name="j2" type="revolute"', 'name="j2" type="floating"'), "joint 'j2'",
                 "floating"),
    "planar": (lambda s: s.replace('name="j3" type="revolute"', 'name="j3" type="planar"'), "joint 'j3'", "planar"),
    "screw": (lambda s: s.replace('name="j3" type="revolute"', 'name="j3" type="screw"'), "joint 'j3'",
              "not supported"),
    "two_parents": (lambda s: s.replace("</robot>", '<joint name="loop" type="fixed"><parent link="l1"/>'
                                        '<child link="l3"/></joint></robot>'), "link 'l3'", "two parents"),
    "mimic": (lambda s: s.replace('<dynamics damping="0.1"/>', '<dynamics damping="0.1"/><mimic joint="j2"/>'),
              "joint 'j3'", "mimic"),
    "two_roots": (lambda s: s.replace("</robot>", '<link name="stray"/></robot>'), "link 'base'", "2 root links"),
    "unknown_link": (lambda s: s.replace('<child link="l3"/>', '<child link="l9"/>'), "joint 'j3'",
                     "link 'l9', which is not defined"),
    "malformed": (lambda s: s.replace("</robot>", "<robot>"), "<urdf>", "not well-formed"),
}


@pytest.mark.parametrize("case", sorted(BAD_URDF))
def test_out_of_scope_urdf_is_refused_naming_the_element(case, tmp_path, capsys, monkeypatch):
    """init and validate both refuse it, exit 2, one line naming the element, before
    anything is compiled (no base-parameter computation, no excitation level)."""
    edit, element, what = BAD_URDF[case]
    p = tmp_path / "bad.urdf"
    p.write_text(edit(arm_c_urdf()))
    monkeypatch.setattr(arm, "base_parameters", lambda *a, **k: pytest.fail("compiled"))
    monkeypatch.setattr(excite, "problem", lambda *a, **k: pytest.fail("compiled"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", urdf.ModelWarning)
        assert main(["init", str(p), "--out", str(tmp_path / "a.toml")]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith(f"config error: init: {element}: ") and what in err, err
        assert not (tmp_path / "a.toml").exists()
        cfg = tmp_path / "c.toml"
        cfg.write_text(f'[arm]\nkind = "mjcf"\nmodel = "bad.urdf"\n')
        assert main(["validate", str(cfg)]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith(f"config error: arm.model: {element}: ") and what in err, err


BAD_MJCF = {
    "free": ('<freejoint name="float"/>', "joint 'float'", "floating base"),
    "ball": ('<joint name="sph" type="ball"/>', "joint 'sph'", "ball joint"),
    "spring": ('<joint name="spr" axis="0 1 0" stiffness="3"/>', "joint 'spr'", "stiffness"),
    "two_joints": ('<joint name="a1" axis="0 1 0"/><joint name="a2" axis="1 0 0"/>', "body 'b'", "2 joints"),
}


@pytest.mark.parametrize("case", sorted(BAD_MJCF))
def test_out_of_scope_mjcf_is_refused_naming_the_element(case, tmp_path, capsys, monkeypatch):
    joint, element, what = BAD_MJCF[case]
    p = tmp_path / "bad.xml"
    p.write_text(f'<mujoco><worldbody><body name="b">{joint}<inertial pos="0 0 0.1" mass="1" '
                 f'diaginertia="0.01 0.01 0.01"/></body></worldbody></mujoco>')
    monkeypatch.setattr(arm, "base_parameters", lambda *a, **k: pytest.fail("compiled"))
    assert main(["init", str(p), "--out", str(tmp_path / "a.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"config error: init: {element}: ") and what in err, err
    with pytest.raises(urdf.ModelError, match=what):
        arm.load_arm.__wrapped__(str(p))


def test_init_flags_and_missing_files_are_config_errors(tmp_path, capsys):
    out = str(tmp_path / "a.toml")
    for argv, start in [(["init", "no_such_arm", "--out", out], "config error: init: no MJCF or URDF model"),
                        (["init", str(tmp_path / "x.urdf"), "--out", out], "config error: init: no MJCF or URDF"),
                        (["init", "three_link", "--out", out, "--controller", "pid"], "config error: --controller: "),
                        (["init", "three_link", "--out", out, "--task", "juggling"], "config error: --task: "),
                        (["init", "three_link", "--out", str(tmp_path / "a.json")], "config error: --out: ")]:
        assert main(argv) == 2
        assert capsys.readouterr().err.strip().splitlines()[-1].startswith(start), argv


# ----------------------------------------------------------------------------- what the model states
def test_model_limits_from_urdf_and_mjcf(tmp_path):
    s = inspection.describe("three_link")
    assert s.format == "urdf" and [j.name for j in s.joints] == ["waist", "shoulder", "elbow"]
    assert [j.range for j in s.joints] == [(-2.8, 2.8), (-1.9, 1.9), (-2.4, 2.4)]
    assert [j.effort for j in s.joints] == [40.0, 60.0, 25.0]
    assert [j.velocity for j in s.joints] == [2.5, 2.5, 3.0]
    b = inspection.describe(_write(tmp_path, "arm_b.xml", ARM_B_MJCF))
    assert b.format == "mjcf" and b.home[0] == "home"
    assert [j.range for j in b.joints] == [(-2.5, 2.5), (-1.6, 1.6), (-2.2, 2.2)]
    # motor: ctrlrange x gear; position servo: forcerange; general: forcerange x gear
    np.testing.assert_allclose([j.effort for j in b.joints], [30.0, 50.0, 20.0])
    assert [j.velocity for j in b.joints] == [None, None, None]
    v = inspection.describe("vp6242")
    assert all(j.range is None and j.effort is None for j in v.joints)
    H, hinv = inspection.inertia_at(v.model, np.zeros(6))
    np.testing.assert_allclose(H, H.T, atol=1e-14)
    np.testing.assert_allclose(hinv, np.diag(np.linalg.inv(H)), rtol=1e-10)


def _write(d, name, text):
    p = Path(d) / name
    p.write_text(text)
    return str(p)


# ----------------------------------------------------------------------------- ncptc init
def test_init_writes_a_commented_config_whose_values_follow_the_rules(tmp_path, capsys):
    out = tmp_path / "sub" / "arm.toml"
    assert main(["init", "three_link", "--out", str(out)]) == 0
    text = out.read_text()
    for tag in ("RULE", "MODEL", "DEFAULT", "SHIPPED"):
        assert tag in text
    cfg = config.load(out)
    assert cfg["arm"]["model"] == "three_link" and cfg["run"]["dtype"] == "float64"
    np.testing.assert_allclose(cfg["controller"]["tau_max"], [40.0, 60.0, 25.0])  # URDF effort
    ex = cfg["excite"]
    np.testing.assert_allclose(ex["q_min"], [-2.6, -1.7, -2.2])  # URDF ranges less chi0 = 0.2
    np.testing.assert_allclose(ex["qd_max"], [2.0, 2.0, 2.0])  # min(0.8 x velocity, 2)
    off = cfg["reference"]["offset"]
    np.testing.assert_allclose(off, 0.0)  # the middle of the ranges
    spec = inspection.describe("three_link")
    H, _ = inspection.inertia_at(spec.model, off)
    np.testing.assert_allclose(cfg["controller"]["Lambda"], [float(f"{x:.1e}") for x in 0.8 * np.diag(H)])
    # the reference keeps the limits
    with jax.enable_x64(True):
        from ncptc_jax.app import build

        ref = build.make_reference(cfg, jnp.float64)
        t = jnp.linspace(0.0, 20.0, 20001)
        q, qd, qdd = (np.asarray(x) for x in jax.vmap(lambda s: excite.references.derivatives(ref, s))(t))
    assert np.all(q >= ex["q_min"]) and np.all(q <= ex["q_max"])
    assert np.all(np.abs(qd) <= ex["qd_max"] + 1e-12) and np.all(np.abs(qdd) <= ex["qdd_max"] + 1e-12)
    # sigma: half the level of this reference, as excite computes it
    with jax.enable_x64(True):
        lev = float(excite.reference_level(excite.problem(cfg), ref)[0])
    assert cfg["learning"]["sigma"] == pytest.approx(excite.round_sig(0.5 * lev), rel=1e-9)
    assert main(["init", "three_link", "--out", str(out)]) == 2  # no overwrite without --force
    assert "exists" in capsys.readouterr().err


def test_init_regulation_and_excitation_tasks_and_mjcf_limits(tmp_path):
    model = _write(tmp_path, "arm_b.xml", ARM_B_MJCF)
    for task, kind in (("regulation", "steps"), ("excitation", "sines")):
        out = tmp_path / f"{task}.toml"
        assert main(["init", model, "--out", str(out), "--task", task]) == 0
        cfg = config.load(out)
        assert cfg["reference"]["kind"] == kind
        np.testing.assert_allclose(cfg["controller"]["tau_max"], [30.0, 50.0, 20.0])  # the actuators
        # the keyframe 'home' is the offset (inside the ranges less the band)
        o = cfg["reference"]["levels"][0] if kind == "steps" else cfg["reference"]["offset"]
        np.testing.assert_allclose(o, [0.3, 0.4, -0.8])
        np.testing.assert_allclose(cfg["excite"]["q_max"], [2.3, 1.4, 2.0])
    lv = config.load(tmp_path / "regulation.toml")["reference"]["levels"]
    assert np.max(np.abs(np.diff(lv, axis=0))) <= 15.0 / 36.0 + 1e-9  # step x wn^2 <= qdd_max


def test_relative_model_paths_work_from_any_directory(tmp_path, monkeypatch):
    """init writes a relative model path relative to the config's folder; config.load reads
    it so from any working directory, and excite's config points at the same file."""
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "arm_c.urdf").write_text(arm_c_urdf())
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", urdf.ModelWarning)
        assert main(["init", "models/arm_c.urdf", "--out", "configs/arm.toml", "--task", "excitation"]) == 0
        assert 'model = "../models/arm_c.urdf"' in (tmp_path / "configs" / "arm.toml").read_text()
        monkeypatch.chdir("/")
        cfg = config.load(tmp_path / "configs" / "arm.toml")
    assert cfg["arm"]["model"] == str((tmp_path / "models" / "arm_c.urdf").resolve())
    assert cfg["n"] == 3


# ----------------------------------------------------------------------------- init -> excite -> run
def _chain(tmp_path, model, iters=None, capsys=None):
    """ncptc init MODEL -> ncptc excite -> ncptc run, without editing; (metrics, report)."""
    cfgp = tmp_path / "arm.toml"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", urdf.ModelWarning)
        assert main(["init", model, "--out", str(cfgp)]) == 0
        if capsys is not None:
            err = capsys.readouterr().err
            assert "warning: link 'base': collision mesh 'package://arm_c/meshes/base.stl' not found" in err
        argv = ["excite", str(cfgp), "--out", str(tmp_path / "ex"), "--no-progress"]
        assert main(argv + (["--iters", str(iters)] if iters is not None else [])) == 0
        assert main(["run", str(tmp_path / "ex" / "excited.toml"), "--out", str(tmp_path / "run"), "--no-figures"]) == 0
    met = json.loads((tmp_path / "run" / "metrics.json").read_text())
    rep = json.loads((tmp_path / "ex" / "excitation.json").read_text())
    return met, rep


def _done_when(met, rep, tmp_path):
    exc = config.load(tmp_path / "ex" / "excited.toml")
    assert exc["learning"]["sigma"] == excite.round_sig(0.5 * rep["after"]["level"]) == rep["sigma"]["value"]
    assert rep["warnings"] == [] and rep["check"]["kept"]
    assert met["ppb_violations"] == 0, met
    assert met["ie_time"] is not None and met["ie_time"] <= exc["learning"]["T_e"]
    assert met["param_time_5pct_all"] is not None and met["param_time_5pct_all"] <= met["Tf_bound"], met
    assert met["param_error_worst_final"] < 0.05


@pytest.mark.slow
def test_chain_on_an_unshipped_urdf_arm(tmp_path, capsys):
    """A URDF arm written here (continuous waist, package:// and missing collision meshes):
    init -> excite -> run with 0 violations, IE declared, every base parameter within 5 %
    from T_f."""
    (tmp_path / "arm_c.urdf").write_text(arm_c_urdf())
    met, rep = _chain(tmp_path, str(tmp_path / "arm_c.urdf"), iters=60, capsys=capsys)
    _done_when(met, rep, tmp_path)


@pytest.mark.slow
def test_chain_on_an_unshipped_mjcf_arm(tmp_path):
    model = _write(tmp_path, "arm_b.xml", ARM_B_MJCF)
    met, rep = _chain(tmp_path, model, iters=60)
    _done_when(met, rep, tmp_path)


@pytest.mark.slow
@pytest.mark.extended
@pytest.mark.parametrize("name", ["vp6242", "panda"])
def test_chain_on_the_shipped_n_link_arms(tmp_path, name):
    """The shipped models have no joint ranges or torque limits: init's defaults throughout."""
    met, rep = _chain(tmp_path, name)
    _done_when(met, rep, tmp_path)


def test_an_mjcf_with_meshes_in_its_meshdir_compiles_from_any_working_directory(tmp_path, monkeypatch):
    """A model whose meshes sit in `<compiler meshdir="assets">` beside it: the arm and the
    plant's MjModel (MJX and the real-time loop's C engine compile it through
    models/mjcf.mj_model_for) load from another working directory, where the kept text
    alone cannot find the meshes."""
    import mujoco

    from ncptc_jax.models import arm as arm_mod
    from ncptc_jax.models.mjcf import mj_model_for

    d = tmp_path / "robot"
    (d / "assets").mkdir(parents=True)
    (d / "assets" / "link.obj").write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    (d / "arm.xml").write_text("""<mujoco model="meshdir_arm">
  <compiler meshdir="assets" angle="radian"/>
  <asset><mesh name="link" file="link.obj"/></asset>
  <worldbody>
    <body name="l1" pos="0 0 0.1">
      <joint name="j1" type="hinge" axis="0 0 1" damping="0.1"/>
      <inertial pos="0.1 0 0" mass="1" diaginertia="0.01 0.01 0.002"/>
      <geom type="mesh" mesh="link" contype="0" conaffinity="0"/>
      <body name="l2" pos="0.2 0 0">
        <joint name="j2" type="hinge" axis="0 1 0" damping="0.1"/>
        <inertial pos="0.1 0 0" mass="0.5" diaginertia="0.005 0.005 0.001"/>
        <geom type="mesh" mesh="link" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
""")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    arm = arm_mod.load_arm(str(d / "arm.xml"))
    assert arm.n == 2 and arm.path == str((d / "arm.xml").resolve())
    with pytest.raises(ValueError):  # the text alone, away from its folder: the meshes are not found
        mujoco.MjModel.from_xml_string(arm.xml)
    m = mj_model_for({"arm": {"kind": "mjcf"}, "run": {"dt": 0.001}}, None, arm)
    assert m.nv == 2 and m.nmesh == 1 and m.opt.timestep == 0.001
