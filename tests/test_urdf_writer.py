"""The calibrated URDF writer: everything but the calibrated inertials / dynamics kept (comments, namespaces,
processing instructions, ``<gazebo>``), friction into ``<dynamics>``, bodies lighter than their fixed links
split physically, atomic writes; checked through Pinocchio's URDF reader (an independent one)."""

from __future__ import annotations

import dataclasses
import xml.dom.minidom
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from hybrid_felan.calibration import identify, parse_free, read_link_inertials, write_calibrated_urdf
from hybrid_felan.conventions import friction_torque, pseudo_inertia
from hybrid_felan.data import CONTACT_FREE_KEY, TrajectoryDataset
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel

SYNTHETIC = """<?xml version="1.0"?>
<?xml-stylesheet type="text/xsl" href="urdf.xsl"?>
<!-- synthetic arm: a comment before the robot -->
<robot name="syn" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <!-- a comment inside the robot -->
  <xacro:property name="length" value="0.3"/>
  <link name="base"/>
  <link name="upper" xmlns:custom="http://example.com/custom" custom:colour="red">
    <inertial>
      <origin xyz="0.01 0 0.15" rpy="0.1 0.2 0.3"/>
      <mass value="2.0"/>
      <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.021" iyz="0" izz="0.004"/>
    </inertial>
    <visual><geometry><box size="0.05 0.05 0.3"/></geometry></visual>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/><axis xyz="0 1 0"/>
    <limit effort="50" velocity="3" lower="-2" upper="2"/>
    <dynamics damping="0.5" friction="0.7" custom:stiction="0.9" xmlns:custom="http://example.com/custom"/>
  </joint>
  <link name="lower">
    <inertial><origin xyz="0 0.01 0.12"/><mass value="1.5"/>
      <inertia ixx="0.012" ixy="0" ixz="0" iyy="0.011" iyz="0" izz="0.002"/></inertial>
  </link>
  <joint name="elbow" type="revolute">
    <origin xyz="0 0 0.3"/><parent link="upper"/><child link="lower"/><axis xyz="0 1 0"/>
    <limit effort="30" velocity="3" lower="-2" upper="2"/>
  </joint>
  <link name="tool">
    <inertial><origin xyz="0.02 0 0.03"/><mass value="0.4"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0003"/></inertial>
  </link>
  <joint name="tool_mount" type="fixed">
    <origin xyz="0 0 0.25" rpy="0 0 0.5"/><parent link="lower"/><child link="tool"/>
  </joint>
  <gazebo reference="lower"><material>Gazebo/Red</material><mu1>0.2</mu1></gazebo>
  <transmission name="elbow_tran"><type>transmission_interface/SimpleTransmission</type>
    <joint name="elbow"><hardwareInterface>EffortJointInterface</hardwareInterface></joint></transmission>
</robot>
<!-- a comment after the robot -->
"""


# --------------------------------------------------------------------------------------------- helpers
def _events(path, masked) -> list[tuple]:
    """Every node of a URDF as parsed by ElementTree's pull parser (comments and PIs also outside the root,
    namespace declarations), with its ancestry; nodes for which ``masked(ancestry)`` is true are left out."""
    parser = ET.XMLPullParser(events=("start", "end", "comment", "pi", "start-ns"))
    parser.feed(path.read_bytes())
    parser.close()
    out, stack = [], []
    for event, node in parser.read_events():
        if event == "start-ns":
            out.append((event, tuple(stack), node))
            continue
        if event == "start":
            stack.append((node.tag, node.get("name")))
        if not masked(stack):
            if event == "end":
                out.append((event, tuple(stack), dict(node.attrib), (node.text or "").strip()))
            elif event in ("comment", "pi"):
                out.append((event, tuple(stack), node.text))
        if event == "end":
            stack.pop()
    return out


def _calibrated_only(links, joints):
    """Mask of the nodes the calibration may change: the inertials of ``links``, the dynamics of ``joints``."""
    def masked(stack) -> bool:
        tags = [t for t, _ in stack]
        return ((len(stack) >= 3 and tags[1] == "link" and stack[1][1] in links and tags[2] == "inertial")
                or (len(stack) >= 3 and tags[1] == "joint" and stack[1][1] in joints and tags[2] == "dynamics"))
    return masked


def _dataset(robot: RobotModel, truth: RobotModel, n: int, seed: int, coulomb, viscous) -> TrajectoryDataset:
    """Random states with the truth's rigid-body torques plus friction (an exactly known target)."""
    rng = np.random.default_rng(seed)
    q = robot.random_configurations(n, rng)
    v, a = rng.standard_normal((n, robot.nv)), rng.standard_normal((n, robot.nv))
    tau = truth.rnea(q, v, a)
    act = robot.actuated_v_slice
    tau[:, act] += friction_torque(v[:, act], np.asarray(coulomb), np.asarray(viscous))
    return TrajectoryDataset(t=0.01 * np.arange(n), q=q, v=v, a=a, tau=tau, robot=robot.name,
                             trajectory=np.zeros(n, dtype=int), metadata={CONTACT_FREE_KEY: True})


def _check_read_back(out, cad: RobotModel, result, report) -> None:
    """Pinocchio's reading of the written file: merged bodies equal the calibration's; the friction of the
    joints written (``report["friction"]``) equals the calibration's, the other joints keep the input's."""
    back = RobotModel.from_urdf(out, floating_base=cad.floating_base, locked_joints=cad.locked_joints)
    np.testing.assert_allclose(back.inertial_parameters(), result.merged_parameters(), rtol=0, atol=1e-9)
    act = cad.actuated_v_slice
    written = np.array([j in report["friction"] for j in cad.joint_names])
    for read, ours, theirs in ((back.model.damping[act], result.viscous, cad.model.damping[act]),
                               (back.model.friction[act], result.coulomb, cad.model.friction[act])):
        np.testing.assert_array_equal(read, np.where(written, ours, theirs))


def _min_eig_ok(pi) -> bool:
    j = pseudo_inertia(pi)
    return pi[0] > 0 and np.linalg.eigvalsh(j).min() >= -1e-10 * np.trace(j)


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    path = tmp_path_factory.mktemp("syn") / "syn.urdf"
    path.write_text(SYNTHETIC)
    return RobotModel.from_urdf(path, floating_base=False)


def _syn_result(syn: RobotModel, elbow_scale: float):
    """A calibration of the synthetic arm (friction identified from data, both bodies freed) whose elbow body
    (links ``lower`` + ``tool``) is ``elbow_scale`` × CAD: a planar arm's joint torques do not fix the last
    body's mass, so the inertial block is set to that known value (physically consistent by scaling)."""
    data = _dataset(syn, syn, 300, 0, (0.3, 0.2), (0.05, 0.08))
    result = identify(syn, data, parse_free(syn, "all"), boxes=None)
    theta = result.theta.copy()
    theta[result.layout.body_slice("elbow")] = elbow_scale * syn.inertial_parameters()[1]
    return dataclasses.replace(result, theta=theta)


# ------------------------------------------------------------------------------------------- the tests
def test_synthetic_urdf_keeps_everything_but_the_calibrated_values(syn, tmp_path):
    """A heavier elbow: its carrier link ``lower`` takes the change, the fixed ``tool`` stays CAD; comments,
    PIs, namespaces, the xacro element, gazebo and transmission blocks, the dynamics' other attribute kept."""
    src = syn.urdf_path
    result = _syn_result(syn, 1.3)
    out = tmp_path / "syn_cal.urdf"
    report = write_calibrated_urdf(result, syn, out)
    assert report["bodies"]["elbow"]["split"] == "cad_children" and report["edited_links"]["elbow"] == ["lower"]
    masked = _calibrated_only({"upper", "lower"}, {"shoulder", "elbow"})
    before, after = _events(src, masked), _events(out, masked)
    assert after == before
    kinds = {e[0] for e in after}
    assert {"comment", "pi", "start-ns"} <= kinds and len([e for e in after if e[0] == "comment"]) == 3
    # the tool link's inertial (not masked above) is CAD's, bit for bit: it was compared with the rest
    # the dynamics: damping / friction are the result's, the namespaced attribute is kept; elbow got one
    joints = {j.get("name"): j for j in ET.parse(out).getroot().findall("joint")}
    dyn = joints["shoulder"].find("dynamics").attrib
    assert dyn["{http://example.com/custom}stiction"] == "0.9"
    assert float(dyn["damping"]) == result.viscous[0] and float(dyn["friction"]) == result.coulomb[0]
    assert joints["elbow"].find("dynamics") is not None
    _check_read_back(out, syn, result, report)
    assert set(report["friction"]) == {"shoulder", "elbow"}
    np.testing.assert_allclose(result.coulomb, (0.3, 0.2), atol=1e-6)  # the data's truth, as a sanity check
    assert report["offsets"] == pytest.approx(dict(zip(syn.joint_names, result.offset)), abs=0)
    assert any("no field for joint torque offsets" in n for n in report["notes"])
    # the written text is a pretty-printed URDF still: the xacro prefix as written, one node per line
    text = out.read_text()
    assert 'xmlns:xacro="http://www.ros.org/wiki/xacro"' in text and "<xacro:property" in text
    assert xml.dom.minidom.parseString(text.encode()).documentElement.tagName == "robot"


def test_a_body_lighter_than_its_fixed_link_is_split_by_cad_mass(syn, tmp_path):
    """Elbow identified at 0.14 × CAD (0.27 kg) though its fixed tool alone is 0.4 kg in CAD: every link gets its
    CAD mass share; each link is consistent, the merged body equals the identified one (Pinocchio)."""
    result = _syn_result(syn, 0.14)
    m_id, m_cad = result.parameters[1, 0], 1.9
    assert m_id == pytest.approx(0.266) and m_id < 0.4  # the case the old writer refused ("would get mass <= 0")
    out = tmp_path / "syn_light.urdf"
    report = write_calibrated_urdf(result, syn, out)
    body = report["bodies"]["elbow"]
    assert body["split"] == "proportional" and "not a physical inertia" in body["reason"]
    assert any("elbow" in n for n in report["notes"])
    _check_read_back(out, syn, result, report)
    # link level, through Pinocchio's unmerged reading: the fixed joint's frame carries the tool link
    full = pin.buildModelFromUrdf(str(out))
    tool = full.frames[full.getFrameId("tool_mount")].inertia
    assert tool.mass == pytest.approx(0.4 * m_id / m_cad, rel=1e-12)
    links = read_link_inertials(out)
    assert links["lower"][0] == pytest.approx(1.5 * m_id / m_cad, rel=1e-12)
    assert all(_min_eig_ok(links[n]) for n in ("upper", "lower", "tool"))


def test_real_panda_bare_defaults_write_link7_and_hand(shared_data, tmp_path):
    """The real Panda, ``--free all`` with the default bounds: body 7 (link 7 + hand + fingers merged) is
    identified lighter than CAD's hand and fingers; the writer splits it by CAD mass and Pinocchio reads the
    identified bodies and friction back; everything else in the file is the input's."""
    from hybrid_felan.data.loaders import load_panda_gaz2019

    panda = RobotModel.from_name("panda")
    data = load_panda_gaz2019(shared_data / "panda_gaz2019")
    data = data.select(np.arange(0, len(data), 5))
    with pytest.warns(UserWarning):  # CAD's inertias do not fit their collision boxes (a known warning)
        result = identify(panda, data, parse_free(panda, "all"))
    out = tmp_path / "panda_cal.urdf"
    report = write_calibrated_urdf(result, panda, out)
    body7 = report["bodies"]["panda_joint7"]
    assert body7["split"] == "proportional"
    ratio = result.parameters[6, 0] / panda.inertial_parameters()[6, 0]
    cad = read_link_inertials(panda.urdf_path)
    for link in ("panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger"):
        assert body7["links"][link] == pytest.approx(ratio * cad[link][0], rel=1e-12)
    _check_read_back(out, panda, result, report)
    full = pin.buildModelFromUrdf(str(out))  # the fingers are joints of their own there
    finger = full.inertias[full.getJointId("panda_finger_joint1")]
    assert finger.mass == pytest.approx(ratio * 0.015, rel=1e-9)
    written = read_link_inertials(out)
    assert all(_min_eig_ok(written[n]) for links in report["edited_links"].values() for n in links)
    masked = _calibrated_only({n for links in report["edited_links"].values() for n in links},
                              set(report["friction"]))
    assert _events(out, masked) == _events(panda.urdf_path, masked)
    dyn = ET.parse(out).getroot().find("joint[@name='panda_joint1']/dynamics").attrib
    assert (dyn["K"], dyn["mu_viscous"]) == ("7000", "16")  # Franka's extra attributes kept
    assert set(report["offsets"]) == set(panda.joint_names)


def test_b1_z1_urdf_round_trip_keeps_its_transmissions_and_comments(tmp_path):
    b1_z1 = RobotModel.from_name("b1_z1")
    free = parse_free(b1_z1, "bodies:link06,FL_calf")  # by link names (the arm's last link, a calf)
    assert free.bodies == ("FL_calf_joint", "joint6")
    truth = b1_z1.inertial_parameters()
    truth[b1_z1.body_names.index("joint6")] *= 1.2
    truth[b1_z1.body_names.index("FL_calf_joint")] *= 0.9
    n = 120
    data = _dataset(b1_z1, b1_z1.with_inertial_parameters(truth), n, 1, np.zeros(b1_z1.nv - 6), np.zeros(b1_z1.nv - 6))
    result = identify(b1_z1, data, dataclasses.replace(free, friction=False, offsets=False), boxes=None)
    out = tmp_path / "b1_z1_cal.urdf"
    report = write_calibrated_urdf(result, b1_z1, out)
    assert report["friction"] == {} and report["offsets"] == {}
    _check_read_back(out, b1_z1, result, report)
    masked = _calibrated_only({n for links in report["edited_links"].values() for n in links}, set())
    after = _events(out, masked)
    assert after == _events(b1_z1.urdf_path, masked)
    assert sum(e[0] == "comment" for e in after) >= 5 and any(e[0] == "end" and e[1][-1][0] == "transmission" for e in after)


def test_links_name_bodies_and_unknown_names_list_links_and_joints(panda):
    by_link = parse_free(panda, "bodies:panda_link7,panda_link6")
    assert by_link.bodies == ("panda_joint6", "panda_joint7")
    assert by_link == parse_free(panda, "bodies:panda_joint6,panda_joint7")
    assert parse_free(panda, "bodies:panda_hand,panda_joint7").bodies == ("panda_joint7",)  # one body, freed once
    with pytest.raises(ConfigError, match=r"unknown body 'panda_link9'; name a joint \(panda_joint1, .*panda_joint7\) "
                                          r"or a link \(panda_hand, .*panda_leftfinger, .*panda_link7"):
        parse_free(panda, "bodies:panda_link9")
    with pytest.raises(ConfigError, match="link 'panda_link0' is fixed to the world"):
        parse_free(panda, "bodies:panda_link0")


def test_calibrate_command_names_an_unknown_link(panda, tmp_path, capsys):
    from hybrid_felan.tools.cli import main

    path = _dataset(panda, panda, 50, 2, np.zeros(7), np.zeros(7)).save(tmp_path / "data.npz")
    before = path.read_bytes()
    rc = main(["calibrate", "--robot", "panda", "--data", str(path), "--free", "bodies:panda_link7,gripper",
               "--out", str(tmp_path / "cal")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("hybrid-felan calibrate: error: unknown body 'gripper'; name a joint (")
    assert "panda_rightfinger" in err and len(err.strip().splitlines()) == 1
    assert path.read_bytes() == before and not (tmp_path / "cal").exists()


def test_a_failed_write_leaves_the_previous_file(syn, tmp_path, monkeypatch):
    result = _syn_result(syn, 1.3)
    out = tmp_path / "syn_cal.urdf"
    write_calibrated_urdf(result, syn, out)
    previous = out.read_bytes()

    def broken(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(xml.dom.minidom.Element, "toxml", broken)
    with pytest.raises(ConfigError, match=r"cannot write .*syn_cal.urdf: No space left on device"):
        write_calibrated_urdf(result, syn, out)
    assert out.read_bytes() == previous and [p.name for p in tmp_path.iterdir()] == ["syn_cal.urdf"]
    with pytest.raises(ConfigError, match="refusing to overwrite the input URDF"):
        write_calibrated_urdf(result, syn, syn.urdf_path)
    monkeypatch.undo()
    negative = _syn_result(syn, -0.5)  # what an uncertified run may hold: refused, nothing written
    with pytest.raises(ConfigError, match=r"cannot write body 'elbow': its identified mass -0.95 kg is not positive"):
        write_calibrated_urdf(negative, syn, tmp_path / "negative.urdf")
    assert not (tmp_path / "negative.urdf").exists()
