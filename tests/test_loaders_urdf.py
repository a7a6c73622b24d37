"""The URDF reader: input forms (path, PathLike, XML text with or without declaration/BOM, bytes in any
declared encoding), urdfdom's leniency (ignored elements, defaults; compared with Pinocchio, whose parser
is urdfdom), floating joints, and a clear ModelError naming the source, the element and the problem for
each malformed case."""
from __future__ import annotations

import pathlib

import numpy as np
import pytest
import torch

import oracles as O
import torch_cmtm as tc

import pinocchio as pin

PARAMS = ("R0", "p0", "axis", "M", "link_R", "link_p", "lower", "upper", "velocity_limit", "effort_limit")


def _same(a, b):
    assert a.link_names == b.link_names and a.joint_names == b.joint_names and a.parent == b.parent
    assert a.jtype == b.jtype and a.mimic == b.mimic and a.name == b.name
    for k in PARAMS:
        assert torch.equal(getattr(a, k), getattr(b, k)), k


ARM = """<robot name="arm">
  <link name="base"><inertial><mass value="2"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>
  <link name="l1"><inertial><origin xyz="0 0 0.1" rpy="0.1 0.2 0.3"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0.001" ixz="0" iyy="0.02" iyz="0" izz="0.03"/></inertial></link>
  <link name="l2"><inertial><mass value="0.5"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.2" rpy="0 0.3 0"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="5" velocity="2"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/><origin xyz="0.1 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="5" velocity="2"/></joint>
</robot>"""


# ---------------------------------------------------------------------------------------------- inputs
def test_every_input_form_gives_the_same_model(tmp_path):
    ref = tc.load_urdf(ARM)
    decl = '<?xml version="1.0" encoding="utf-8"?>\n'
    p = tmp_path / "arm.urdf"
    p.write_bytes((decl + ARM).encode())
    forms = {
        "str path": str(p), "PathLike": p, "pathlib": pathlib.Path(str(p)),
        "text with declaration": decl + ARM, "text with BOM": "\ufeff" + decl + ARM,
        "text with comments and whitespace": "  \n<!-- a comment -->\n" + ARM,
        "bytes": ARM.encode(), "bytes with BOM": b"\xef\xbb\xbf" + (decl + ARM).encode(),
        "utf-16 bytes": ('<?xml version="1.0" encoding="utf-16"?>\n' + ARM).encode("utf-16"),
        "bytearray": bytearray(ARM.encode()),
    }
    for what, src in forms.items():
        _same(tc.load_urdf(src), ref)
    # a declared latin-1 file with a non-ASCII name
    lat = ('<?xml version="1.0" encoding="ISO-8859-1"?>\n' + ARM.replace('name="arm"', 'name="bras_é"'))
    p2 = tmp_path / "latin.urdf"
    p2.write_bytes(lat.encode("latin-1"))
    assert tc.load_urdf(p2).name == "bras_é" == tc.load_urdf(lat).name


def test_every_example_robot_data_file_with_declaration_loads():
    """The 17 files of the issue (``<?xml ... encoding=...?>``), e.g. UR5, Go2, ANYmal C, double pendulum."""
    for rel in ("ur_description/urdf/ur5_robot.urdf", "go2_description/urdf/go2.urdf",
                "anymal_c_simple_description/urdf/anymal.urdf",
                "double_pendulum_description/urdf/double_pendulum_continuous.urdf"):
        path = O.erd_path(rel)
        with open(path, "rb") as fh:
            data = fh.read()
        assert data.lstrip().startswith(b"<?xml")
        a, b, c = tc.load_urdf(path), tc.load_urdf(data), tc.load_urdf(data.decode("utf-8"))
        _same(a, b)
        _same(a, c)


# ---------------------------------------------------------------------------------------------- leniency
NOISE = """<robot name="arm" version="1.0" xmlns:xacro="http://www.ros.org/wiki/xacro" foo="bar">
  <material name="grey"><color rgba="0.5 0.5 0.5 1"/><texture/></material>
  <gazebo reference="l1"><sensor type="camera" name="cam"><update_rate>30</update_rate></sensor></gazebo>
  <transmission name="t1"><type>transmission_interface/SimpleTransmission</type>
    <joint name="j1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="m1"><mechanicalReduction>50</mechanicalReduction></actuator></transmission>
  <link name="base" extra="1"><inertial><mass value="2"/><inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
    <visual><geometry><mesh/></geometry><material name="undefined_elsewhere"><texture/></material></visual>
    <collision><geometry><box/><sphere radius="x"/></geometry></collision></link>
  <link name="l1"><inertial><origin xyz="0 0 0.1" rpy="0.1 0.2 0.3"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0.001" ixz="0" iyy="0.02" iyz="0" izz="0.03"/></inertial>
    <visual><geometry><capsule radius="0.1" length="0.2"/></geometry></visual>
    <sensor name="imu"><imu/></sensor><unknown_element a="b"/></link>
  <link name="l2"><inertial><mass value="0.5"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <collision><geometry><mesh filename="package://nowhere/missing.stl" scale="1 2"/></geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.2" rpy="0 0.3 0"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="5" velocity="2"/><dynamics damping="0.7" friction="x"/>
    <calibration rising="0.1"/><safety_controller k_velocity="1" soft_lower_limit="-0.9"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/><origin xyz="0.1 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="5" velocity="2"/></joint>
  <xacro:property name="unused" value="1"/>
</robot>"""


def test_ignored_content_never_rejects_a_file():
    """Visual/collision of any kind (even malformed), materials, textures, transmissions, gazebo, sensors,
    dynamics/calibration/safety, unknown elements and attributes: the model is the one without them."""
    _same(tc.load_urdf(NOISE), tc.load_urdf(ARM))
    ns = ARM.replace('<robot name="arm">', '<robot name="arm" xmlns="http://example.com/urdf">')
    _same(tc.load_urdf(ns), tc.load_urdf(ARM))


def test_issue_files_that_failed_load():
    """iCub (texture without filename), Romeo LAAS (material texture), PR2 (transmissions)."""
    for rel in ("icub_description/robots/icub.urdf", "romeo_description/urdf/romeo_laas_small.urdf",
                "pr2_description/urdf/pr2.urdf"):
        assert tc.load_urdf(O.erd_path(rel)).nv > 0


DEFAULTS = """<robot name="defaults">
  <link name="base"/>
  <link name="a"><inertial><mass value="1.5"/><inertia ixx="0.1" ixy="0.01" ixz="0" iyy="0.2" iyz="0" izz="0.3"/></inertial></link>
  <link name="b"/>
  <link name="c"><inertial><origin xyz="0.1 0 0"/><mass value="0.7"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.02"/></inertial></link>
  <link name="d"><inertial><origin rpy="0.3 0 0"/><mass value="0.3"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.03"/></inertial></link>
  <joint name="no_origin_no_axis" type="revolute"><parent link="base"/><child link="a"/>
    <limit effort="1" velocity="1"/></joint>
  <joint name="massless_child" type="continuous"><parent link="a"/><child link="b"/><origin xyz="0 0.3 0"/></joint>
  <joint name="no_axis" type="prismatic"><parent link="b"/><child link="c"/><limit effort="2" velocity="3"/></joint>
  <joint name="mimicking" type="revolute"><parent link="c"/><child link="d"/><axis xyz="0 0 2"/>
    <limit lower="-2" upper="3" effort="4" velocity="5"/><mimic joint="no_origin_no_axis"/></joint>
</robot>"""


def test_urdfdom_defaults_match_pinocchio(tmp_path):
    """Missing origin = identity, missing axis (or xyz) = (1, 0, 0), no inertial = massless, continuous =
    revolute without position limits, limit lower/upper default 0, mimic defaults (1, 0): same numbers as
    Pinocchio, fixed and floating base."""
    p = tmp_path / "defaults.urdf"
    p.write_text(DEFAULTS)
    m = tc.load_urdf(p)
    assert m.joint_types == ["revolute", "revolute", "prismatic", "revolute"]
    # <axis/> without xyz: urdfdom leaves a zero axis (Pinocchio then normalises a zero vector); we take the
    # URDF default (1, 0, 0), the same model as no <axis> at all
    _same(tc.load_urdf(DEFAULTS.replace('<limit effort="2" velocity="3"/>', '<limit effort="2" velocity="3"/><axis/>')), m)
    s = lambda n: m.q_slice(n).start
    assert (float(m.lower[s("no_origin_no_axis")]), float(m.upper[s("no_origin_no_axis")])) == (0.0, 0.0)
    assert np.isinf(float(m.lower[s("massless_child")])) and np.isinf(float(m.upper[s("massless_child")]))
    assert float(m.effort_limit[s("mimicking")]) == 4.0 and float(m.velocity_limit[s("mimicking")]) == 5.0
    assert np.isinf(float(m.effort_limit[s("massless_child")]))
    assert m.mimic == {"mimicking": ("no_origin_no_axis", 1.0, 0.0)}
    for b, n in ((m._body_of_joint("no_origin_no_axis"), (1, 0, 0)), (m._body_of_joint("no_axis"), (1, 0, 0)),
                 (m._body_of_joint("mimicking"), (0, 0, 1))):
        assert torch.equal(m.axis[b], torch.tensor(n, dtype=torch.float64))
    assert float(m.M[m._body_of_joint("massless_child")].abs().max()) == 0.0
    for fb in (False, True):
        mm = tc.load_urdf(p, floating_base=fb)
        pm = pin.buildModelFromUrdf(str(p), *([pin.JointModelFreeFlyer()] if fb else []))
        errs = O.compare_with_pinocchio(mm, pm, 3, seed=fb)
        assert max(errs.values()) < 1e-12, errs


def test_unnamed_robot_loads():
    """urdfdom refuses ``<robot>`` without a name; we call it "robot". (example-robot-data's ur3.urdf, the
    one file Pinocchio refuses for that reason, is an empty ``<robot>`` besides: no links.)"""
    assert tc.load_urdf(ARM.replace(' name="arm"', "", 1)).name == "robot"
    with pytest.raises(tc.ModelError, match="ur3.urdf': <robot> has no <link>"):
        tc.load_urdf(O.erd_path("ur_description/urdf/ur3.urdf"))


# ---------------------------------------------------------------------------------------------- floating
FLOAT = ARM.replace('<robot name="arm">', '<robot name="arm"><link name="world"/>'
                    '<joint name="float" type="floating"><parent link="world"/><child link="base"/>'
                    '<origin xyz="0.1 0.2 0.3" rpy="0.3 0.2 0.1"/></joint>')


def test_floating_joint_from_the_root_is_the_free_joint(tmp_path):
    """As Pinocchio reads it (a FreeFlyer placed at the joint origin); equal to floating_base=True when the
    origin is the identity."""
    p = tmp_path / "float.urdf"
    p.write_text(FLOAT)
    m = tc.load_urdf(p)
    assert m.joint_names[0] == "float" and m.joint_types[0] == "free" and m.nv == 8 and not m.floating_base
    errs = O.compare_with_pinocchio(m, pin.buildModelFromUrdf(str(p)), 4, seed=2)
    assert max(errs.values()) < 1e-12, errs
    ident = FLOAT.replace('<origin xyz="0.1 0.2 0.3" rpy="0.3 0.2 0.1"/>', "")
    a, b = tc.load_urdf(ident), tc.load_urdf(ARM, floating_base=True)
    q, qd, qdd = (torch.as_tensor(x) for x in O.random_state(b, 3, seed=4))
    torch.testing.assert_close(tc.inverse_dynamics(a, q, qd, qdd), tc.inverse_dynamics(b, q, qd, qdd), rtol=0, atol=1e-12)
    fa, fb = tc.forward_kinematics(a, q, qd, qdd), tc.forward_kinematics(b, q, qd, qdd)
    ia = [a.link(n) for n in b.link_names]
    torch.testing.assert_close(fa.p[:, ia], fb.p, rtol=0, atol=1e-12)
    torch.testing.assert_close(fa.twist[:, ia], fb.twist, rtol=0, atol=1e-12)


def test_floating_joint_elsewhere_is_an_error():
    inner = ARM.replace('type="prismatic"', 'type="floating"')
    with pytest.raises(tc.ModelError, match=r"XML text: floating joint 'j2' \('l1' -> 'l2'\): a floating joint is "
                                            "supported only as a child of the root link"):
        tc.load_urdf(inner)
    heavy = FLOAT.replace('<link name="world"/>', '<link name="world"><inertial><mass value="1"/>'
                          '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>')
    with pytest.raises(tc.ModelError, match="floating joint 'float'.*massless"):
        tc.load_urdf(heavy)
    with pytest.raises(tc.ModelError, match=r"floating_base=True, but the file already has floating joint\(s\) \['float'\]"):
        tc.load_urdf(FLOAT, floating_base=True)


# ---------------------------------------------------------------------------------------------- errors
INERTIA = '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>'
BAD = [  # (what, replacement applied to ARM, expected message)
    ("NaN mass", ('<mass value="1"/>', '<mass value="nan"/>'), r"link 'l1' <mass value>: non-finite value 'nan'"),
    ("inf mass", ('<mass value="1"/>', '<mass value="inf"/>'), r"link 'l1' <mass value>: non-finite value 'inf'"),
    ("negative mass", ('<mass value="1"/>', '<mass value="-1"/>'), r"link 'l1': negative mass -1.0"),
    ("malformed mass", ('<mass value="1"/>', '<mass value="1.0.0"/>'), r"link 'l1' <mass value>: not a number: '1.0.0'"),
    ("xacro mass", ('<mass value="1"/>', '<mass value="${m}"/>'), r"not a number: '\$\{m\}' \(a xacro expression\? run xacro first\)"),
    ("inf inertia", ('ixy="0.001"', 'ixy="-inf"'), r"link 'l1' <inertia ixy>: non-finite value '-inf'"),
    ("missing inertia attribute", ('ixx="0.01" ixy="0.001"', 'ixy="0.001"'), r"link 'l1' <inertia ixx>: missing"),
    ("no mass", ('<mass value="1"/>', ''), r"link 'l1': <inertial> has no <mass>"),
    ("no inertia", ('<mass value="0.5"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>', '<mass value="0.5"/>'),
     r"link 'l2': <inertial> has no <inertia>"),
    ("NaN inertial origin", ('<origin xyz="0 0 0.1"', '<origin xyz="0 NaN 0.1"'), r"link 'l1' <inertial> <origin xyz>: non-finite"),
    ("NaN joint origin", ('<origin xyz="0 0 0.2"', '<origin xyz="0 0 nan"'), r"joint 'j1' <origin xyz>: non-finite"),
    ("inf rpy", ('rpy="0 0.3 0"', 'rpy="0 inf 0"'), r"joint 'j1' <origin rpy>: non-finite"),
    ("short xyz", ('<origin xyz="0.1 0 0"/>', '<origin xyz="0.1 0"/>'), r"joint 'j2' <origin xyz>: expected 3 numbers, got '0.1 0'"),
    ("zero axis", ('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'), r"joint 'j1': zero axis"),
    ("NaN axis", ('<axis xyz="0 1 0"/>', '<axis xyz="0 nan 0"/>'), r"joint 'j1' <axis xyz>: non-finite"),
    ("NaN limit", ('lower="-1"', 'lower="nan"'), r"joint 'j1' <limit lower>: non-finite"),
    ("garbage limit", ('effort="5" velocity="2"/></joint>\n  <joint name="j2"', 'effort="five" velocity="2"/></joint>\n  <joint name="j2"'),
     r"joint 'j1' <limit effort>: not a number: 'five'"),
    ("unknown parent", ('<parent link="l1"/>', '<parent link="ghost"/>'), r"joint 'j2' names unknown parent link 'ghost'"),
    ("unknown child", ('<child link="l2"/>', '<child link="ghost"/>'), r"joint 'j2' names unknown child link 'ghost'"),
    ("no parent", ('<parent link="l1"/>', ''), r"joint 'j2': no <parent link=...>"),
    ("no type", ('name="j2" type="prismatic"', 'name="j2"'), r"joint 'j2': no type attribute"),
    ("unknown type", ('type="prismatic"', 'type="screw"'), r"joint 'j2' has unknown type 'screw'"),
    ("unnamed joint", ('name="j2" ', ''), r"joint #2: <joint> without a name"),
    ("unnamed link", ('<link name="l2">', '<link>'), r"link #3: <link> without a name"),
    ("duplicate link", ('<link name="l2">', '<link name="l1">'), r"duplicate link name 'l1'"),
    ("duplicate joint", ('name="j2"', 'name="j1"'), r"duplicate joint name 'j1'"),
    ("mimic without joint", ('<axis xyz="1 0 0"/>', '<axis xyz="1 0 0"/><mimic multiplier="2"/>'), r"joint 'j2': <mimic> without a joint"),
    ("NaN mimic", ('<axis xyz="1 0 0"/>', '<axis xyz="1 0 0"/><mimic joint="j1" offset="nan"/>'), r"joint 'j2' <mimic offset>: non-finite"),
    ("loop", ('<parent link="l1"/><child link="l2"/>', '<parent link="l2"/><child link="l1"/>'), r"link 'l1' has two parent joints"),
    ("no links", None, r"<robot> has no <link>"),
    ("truncated", None, r"malformed XML in XML text: (no element found|unclosed token)"),
    ("sdf", None, r"no <robot> element found \(the root element is <sdf>\) \(an SDF file: use torch_cmtm.load_sdf\)"),
    ("mjcf", None, r"the root element is <mujoco>\) \(an MJCF file: use torch_cmtm.load_mjcf\)"),
]


@pytest.mark.parametrize("what,edit,msg", BAD, ids=[b[0] for b in BAD])
def test_malformed_files_raise_model_error(what, edit, msg):
    if what == "no links":
        xml = '<robot name="x"></robot>'
    elif what == "truncated":
        xml = ARM[:len(ARM) // 2]
    elif what == "sdf":
        xml = '<sdf version="1.6"><model name="m"/></sdf>'
    elif what == "mjcf":
        xml = "<mujoco/>"
    else:
        assert edit[0] in ARM, edit[0]
        xml = ARM.replace(edit[0], edit[1], 1)
    with pytest.raises(tc.ModelError, match=msg) as e:
        tc.load_urdf(xml)
    assert str(e.value).startswith("load_urdf: XML text") or "malformed XML in XML text" in str(e.value)
    assert len(str(e.value)) < 400  # never the document


def test_errors_name_the_file_and_never_echo_the_document(tmp_path):
    p = tmp_path / "bad.urdf"
    p.write_text(ARM.replace('<mass value="1"/>', '<mass value="nan"/>'))
    with pytest.raises(tc.ModelError, match=rf"load_urdf: '{p}': link 'l1' <mass value>: non-finite"):
        tc.load_urdf(p)
    big = ARM.replace("</robot>", "<!--" + "x" * 100000 + "--><link name='l1'/></robot>")
    with pytest.raises(tc.ModelError) as e:
        tc.load_urdf(big)
    assert "duplicate link name 'l1'" in str(e.value) and len(str(e.value)) < 200
    with pytest.raises(FileNotFoundError, match="no such file") as e:
        tc.load_urdf("not xml at all\n" * 1000)
    assert len(str(e.value)) < 400
    with pytest.raises(TypeError, match="expected a path, XML text"):
        tc.load_urdf(42)
