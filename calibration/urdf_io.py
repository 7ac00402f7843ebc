"""Write a calibrated URDF: the input's XML with edited ``<inertial>`` and ``<dynamics>`` elements, as a new file.

The input is edited as a DOM (:mod:`xml.dom.minidom`), not re-serialised from a namespace-resolved tree:
comments and processing instructions (also those before and after ``<robot>``), namespace declarations and
prefixed names (``xmlns:xacro``, ``xacro:property``), ``<gazebo>`` / ``<transmission>`` blocks, attribute and
element order all stay as they were. Only these change: the inertials of the links whose body was identified,
``damping`` / ``friction`` of the joints whose friction the calibration holds, relative mesh paths (made
absolute, the file lives elsewhere), and a payload link and joint when asked for.

Pinocchio merges the links joined by fixed (and locked) joints into one body per joint, so a body's identified
parameters ``π_id`` (joint frame) do not map to one URDF link. The writer splits them so that the links sum
to ``π_id`` exactly (``Σ_l A(X_l) π_l = π_id``, ``X_l`` the link's placement in the joint frame) and every
edited link is physically consistent (``J(π_l) ⪰ 0``, mass > 0):

``"cad_children"``
    The body's heaviest link (its carrier) gets ``π_id − Σ_others A(X_l) π_l^CAD``; the other links keep their
    CAD inertials. Used when that difference is physically consistent.
``"proportional"``
    Otherwise (the identified body is lighter than, or shaped unlike, the CAD links it must carry): every link
    of CAD mass ``m_l > 0`` gets the fraction ``m_l / Σ m^CAD`` of the identified mass distribution,
    ``π_l = (m_l / Σ m^CAD) A(X_l⁻¹) π_id``. The links' masses are their CAD masses scaled by the body's
    identified-to-CAD mass ratio, each is consistent (a congruence of ``J(π_id) ⪰ 0``) and no link is
    massless; massless CAD links stay untouched.

A payload becomes a new link on a fixed joint at its frame (or, with ``payload_as="merge"``, is added to the
inertial of the link that carries the frame). Identified friction goes into each joint's
``<dynamics damping="f_v" friction="f_c"/>`` (other attributes kept); URDF has no field for torque offsets,
so they are only in the returned report. Reloading the file with Pinocchio (same root joint and locked joints)
reproduces the identified bodies, Coulomb and viscous coefficients to rounding (1e-9 tested).
"""

from __future__ import annotations

import xml.dom.minidom as minidom
import xml.etree.ElementTree as ET
from pathlib import Path
from xml.parsers.expat import ExpatError

import numpy as np
import pinocchio as pin

from hybrid_felan.conventions import (
    N_INERTIAL, is_physically_consistent, mass_com_inertia_from_parameters, parameters_from_mass_com_inertia,
    pseudo_inertia,
)
from hybrid_felan.errors import ConfigError, RobotModelError
from hybrid_felan.io import atomic_file
from hybrid_felan.robots import RobotModel

from .regressor import link_bodies, payload_map

__all__ = ["write_calibrated_urdf", "read_link_inertials", "URDFWriteReport", "CONSISTENCY_TOLERANCE"]

#: an edited link counts as physically consistent when ``λ_min(J(π)) ≥ −CONSISTENCY_TOLERANCE · tr J(π_body)``
CONSISTENCY_TOLERANCE = 1e-10


def _fmt(x: float) -> str:
    return repr(float(x))


def _rpy_matrix(rpy) -> np.ndarray:
    return pin.rpy.rpyToMatrix(*[float(v) for v in rpy])


def _link_parameters(link: ET.Element) -> np.ndarray:
    """(10,) parameters of a URDF link's ``<inertial>`` in the link frame (zeros when absent)."""
    inertial = link.find("inertial")
    if inertial is None:
        return np.zeros(N_INERTIAL)
    origin = inertial.find("origin")
    xyz = np.zeros(3) if origin is None else np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
    rpy = np.zeros(3) if origin is None else np.array([float(v) for v in origin.get("rpy", "0 0 0").split()])
    mass_el = inertial.find("mass")
    mass = float(mass_el.get("value")) if mass_el is not None else 0.0
    i = inertial.find("inertia")
    vals = {k: float(i.get(k, 0.0)) for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")} if i is not None else {}
    ic = np.array([[vals.get("ixx", 0), vals.get("ixy", 0), vals.get("ixz", 0)],
                   [vals.get("ixy", 0), vals.get("iyy", 0), vals.get("iyz", 0)],
                   [vals.get("ixz", 0), vals.get("iyz", 0), vals.get("izz", 0)]])
    rot = _rpy_matrix(rpy)
    return parameters_from_mass_com_inertia(mass, xyz, rot @ ic @ rot.T)


def read_link_inertials(path) -> dict[str, np.ndarray]:
    """Parameters (10,) of every link of a URDF, in its link frame (kg, kg·m, kg·m²)."""
    root = ET.parse(path).getroot()
    return {link.get("name"): _link_parameters(link) for link in root.findall("link")}


class URDFWriteReport(dict):
    """What was written (JSON-ready).

    Keys: ``path``; ``edited_links`` {body: [link, …]}; ``bodies`` {body: {``split`` ("cad_children" or
    "proportional"), ``links`` {link: written mass, kg}, ``identified_mass``, ``cad_mass`` (kg), ``reason``}};
    ``friction`` {joint: {``coulomb`` N·m, ``viscous`` N·m·s/rad}} as written into ``<dynamics>``; ``offsets``
    {joint: N·m} (not in the URDF: it has no field for them); ``payload_link``; ``notes``; ``warnings``.
    """


# ---------------------------------------------------------------------------------------------- DOM edits
def _elements(parent, tag: str) -> list:
    return [n for n in parent.childNodes if n.nodeType == n.ELEMENT_NODE and n.tagName == tag]


def _indent_of(node) -> str:
    """The whitespace before ``node`` on its line ('' when it shares its line)."""
    prev = node.previousSibling
    if prev is not None and prev.nodeType == prev.TEXT_NODE and "\n" in prev.data:
        text = prev.data.rsplit("\n", 1)[1]
        return text if not text.strip() else ""
    return ""


def _append(parent, tag: str, **attrs):
    """A new child element at the end of ``parent``, indented like its siblings (or one step deeper)."""
    doc = parent.ownerDocument
    element = doc.createElement(tag)
    for k, v in attrs.items():
        element.setAttribute(k, v)
    siblings = [n for n in parent.childNodes if n.nodeType == n.ELEMENT_NODE]
    indent = _indent_of(siblings[-1]) if siblings else _indent_of(parent) + "  "
    last = parent.lastChild
    tail = last if last is not None and last.nodeType == last.TEXT_NODE and not last.data.strip() else None
    if tail is None:
        parent.appendChild(doc.createTextNode("\n" + indent))
        parent.appendChild(element)
        parent.appendChild(doc.createTextNode("\n" + _indent_of(parent)))
    else:
        parent.insertBefore(doc.createTextNode("\n" + indent), tail)
        parent.insertBefore(element, tail)
    return element


def _child(parent, tag: str):
    found = _elements(parent, tag)
    return found[0] if found else _append(parent, tag)


def _set_inertial(link, pi: np.ndarray) -> None:
    """Write ``pi`` (10,) (link frame) into the link's ``<inertial>``: CoM in ``origin xyz``, ``rpy`` zero, the
    inertia about the CoM in the link axes; existing elements are edited in place (other attributes kept)."""
    mass, com, inertia = mass_com_inertia_from_parameters(pi)
    inertial = _child(link, "inertial")
    origin, mass_el, inertia_el = (_child(inertial, tag) for tag in ("origin", "mass", "inertia"))
    origin.setAttribute("xyz", " ".join(_fmt(c) for c in com))
    origin.setAttribute("rpy", "0 0 0")
    mass_el.setAttribute("value", _fmt(mass))
    for name, (r, c) in {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2),
                         "izz": (2, 2)}.items():
        inertia_el.setAttribute(name, _fmt(inertia[r, c]))


def _absolute_meshes(root, folder: Path) -> None:
    for mesh in root.getElementsByTagName("mesh"):
        name = mesh.getAttribute("filename")
        if name and "://" not in name and not Path(name).is_absolute():
            mesh.setAttribute("filename", str((folder / name).resolve()))


def _serialise(doc) -> bytes:
    """The document with an XML declaration and every top-level node (comments, PIs, ``<robot>``) on its line."""
    parts = [node.toxml() for node in doc.childNodes]
    return ('<?xml version="1.0" encoding="utf-8"?>\n' + "\n".join(parts) + "\n").encode("utf-8")


# ------------------------------------------------------------------------------------------- body split
def _split_body(identified: np.ndarray, cad_links: dict[str, np.ndarray], placements: dict[str, pin.SE3]):
    """Link parameters (link frames) summing to ``identified`` (joint frame); see the module docstring.

    Returns
    -------
    new : dict link -> (10,)
        The links to write (the others keep their CAD inertials).
    split : str
        "cad_children" or "proportional".
    reason : str
    """
    masses = {name: float(p[0]) for name, p in cad_links.items()}
    carrier = max(cad_links, key=lambda n: masses[n])
    to_joint = {n: payload_map(placements[n]) for n in cad_links}
    to_link = {n: payload_map(placements[n].inverse()) for n in cad_links}
    tol = CONSISTENCY_TOLERANCE * float(np.trace(pseudo_inertia(identified)))
    others = sum((to_joint[n] @ cad_links[n] for n in cad_links if n != carrier), np.zeros(N_INERTIAL))
    rest = to_link[carrier] @ (identified - others)
    if rest[0] > 0 and is_physically_consistent(rest, tol):
        return {carrier: rest}, "cad_children", (
            f"{carrier!r} carries the identified body minus its fixed links' CAD inertials")
    total = sum(masses.values())
    shares = {n: m / total for n, m in masses.items() if m > 0} if total > 0 else {carrier: 1.0}
    why = (f"the identified body ({identified[0]:.4g} kg) minus the CAD inertials of the links fixed to "
           f"{carrier!r} ({others[0]:.4g} kg) is not a physical inertia (mass {rest[0]:.4g} kg)")
    return {n: w * (to_link[n] @ identified) for n, w in shares.items()}, "proportional", (
        f"{why}: every link carries its CAD mass share of the identified body")


def _body_links(cad: RobotModel, body: str, urdf_links) -> list[str]:
    names = [link for link, b in link_bodies(cad).items() if b == body and link in urdf_links]
    if not names:
        raise RobotModelError(f"no URDF link found for body {body!r}")
    return names


# ---------------------------------------------------------------------------------------------- writer
def write_calibrated_urdf(result, cad: RobotModel, path, *, payload_as: str = "link",
                          payload_link: str = "calibrated_payload") -> URDFWriteReport:
    """Write the calibrated URDF of a :class:`CalibrationResult` as a new file (atomically).

    Parameters
    ----------
    result : CalibrationResult
    cad : RobotModel
        The model the calibration was made on (its URDF is the template; it is never overwritten).
    path : path
        The new file.
    payload_as : {"link", "merge"}
        A payload as a new fixed link at its frame, or added to the inertial of the link carrying the frame.
    payload_link : str
        Name of the new payload link (``_`` appended while it clashes with a link of the URDF).

    Returns
    -------
    URDFWriteReport
        Which links carry each identified body and how it was split, the friction written, the offsets not
        written (no URDF field), notes and warnings.

    Raises
    ------
    ConfigError
        ``path`` is the input URDF, the robot has no URDF (or it cannot be read), a bad ``payload_as``, or a
        calibration of another robot.
    RobotModelError
        A body has no URDF link, or an actuated joint no URDF joint.
    """
    if cad.urdf_path is None:
        raise ConfigError(f"{cad.name} has no URDF to edit")
    src = Path(cad.urdf_path).resolve()
    dst = Path(path)
    if dst.resolve() == src:
        raise ConfigError(f"refusing to overwrite the input URDF {src}: give a new path")
    if payload_as not in ("link", "merge"):
        raise ConfigError(f"payload_as must be 'link' or 'merge', got {payload_as!r}")
    if cad.body_names != result.layout.body_names:
        raise ConfigError(f"calibration of {result.robot!r} does not match robot {cad.name!r}")
    try:
        doc = minidom.parse(str(src))
        cad_links = read_link_inertials(src)
    except (ExpatError, ET.ParseError, OSError) as err:
        raise ConfigError(f"cannot read the URDF {src}: {err}") from err
    root = doc.documentElement
    links = {link.getAttribute("name"): link for link in _elements(root, "link")}
    joints = {joint.getAttribute("name"): joint for joint in _elements(root, "joint")}
    model = cad.model
    report = URDFWriteReport(path=str(dst), edited_links={}, bodies={}, friction={}, offsets={},
                             payload_link=None, notes=[], warnings=[])
    identified = result.parameters
    cad_params = cad.inertial_parameters()
    current = dict(cad_links)  # link -> parameters as the document holds them now
    for k, body in enumerate(cad.body_names):
        if not np.any(identified[k] != cad_params[k]):
            continue
        if not identified[k][0] > 0:
            raise ConfigError(f"cannot write body {body!r}: its identified mass {identified[k][0]:.4g} kg is not "
                              "positive (an uncertified calibration?)")
        if not is_physically_consistent(identified[k], CONSISTENCY_TOLERANCE * np.trace(pseudo_inertia(identified[k]))):
            report["warnings"].append(f"body {body!r} is not physically consistent as identified (an uncertified "
                                      "calibration?): the links written for it are not either")
        names = _body_links(cad, body, links)
        placements = {n: pin.SE3(model.frames[cad.frame_id(n)].placement) for n in names}
        new, split, reason = _split_body(identified[k], {n: cad_links[n] for n in names}, placements)
        for name, pi in new.items():
            _set_inertial(links[name], pi)
        current.update(new)
        report["edited_links"][body] = sorted(new)
        report["bodies"][body] = {"split": split, "links": {n: float(p[0]) for n, p in new.items()},
                                  "identified_mass": float(identified[k][0]), "cad_mass": float(cad_params[k][0]),
                                  "reason": reason}
        if split != "cad_children":
            report["notes"].append(f"body {body!r}: {reason}")
    _write_friction(result, joints, report)
    if result.layout.payload_frame is not None and result.payload is not None:
        _write_payload(result, cad, root, links, cad_links, current, payload_as, payload_link, report)
    _absolute_meshes(root, src.parent)
    with atomic_file(dst, "wb") as fh:
        fh.write(_serialise(doc))
    return report


def _write_friction(result, joints: dict, report: URDFWriteReport) -> None:
    """``<dynamics damping= friction=>`` of every joint whose friction was identified or came from a prior
    calibration (nonzero); joints with neither keep the URDF's values. Offsets go to the report only."""
    lay = result.layout
    free = set(np.asarray(result.free_indices).tolist())
    coulomb, viscous, offset = result.coulomb, result.viscous, result.offset
    for k, joint in enumerate(lay.joint_names):
        if lay.coulomb.start + k in free or lay.viscous.start + k in free or coulomb[k] != 0 or viscous[k] != 0:
            if joint not in joints:
                raise RobotModelError(f"joint {joint!r} of the calibration is not a joint of the URDF")
            dynamics = _child(joints[joint], "dynamics")
            dynamics.setAttribute("damping", _fmt(viscous[k]))
            dynamics.setAttribute("friction", _fmt(coulomb[k]))
            report["friction"][joint] = {"coulomb": float(coulomb[k]), "viscous": float(viscous[k])}
        if lay.offset.start + k in free or offset[k] != 0:
            report["offsets"][joint] = float(offset[k])
    if report["offsets"]:
        report["notes"].append("URDF has no field for joint torque offsets: they are in this report (offsets, N·m) "
                               "and in the calibration result only")


def _write_payload(result, cad: RobotModel, root, links: dict, cad_links: dict, current: dict, payload_as: str,
                   payload_link: str, report: URDFWriteReport) -> None:
    """The payload as a new link on a fixed joint at its frame, or merged into its host link's inertial (the
    link of the frame, else the body's heaviest CAD link; ``current``: link -> parameters as the document holds
    them)."""
    model = cad.model
    frame = model.frames[cad.frame_id(result.layout.payload_frame)]
    body = cad.body_names[frame.parentJoint - 1]
    candidates = _body_links(cad, body, links)
    host = frame.name if frame.name in candidates else max(candidates, key=lambda n: cad_links[n][0])
    in_host = pin.SE3(model.frames[cad.frame_id(host)].placement).inverse() * pin.SE3(frame.placement)
    if not result.payload[0] > 0:
        raise ConfigError(f"cannot write the payload: its identified mass {result.payload[0]:.4g} kg is not positive")
    if payload_as == "merge":
        _set_inertial(links[host], current[host] + payload_map(in_host) @ result.payload)
        report["payload_link"] = host
        return
    name = payload_link
    while name in links:
        name += "_"
    _set_inertial(_append(root, "link", name=name), result.payload)
    joint = _append(root, "joint", name=f"{name}_joint", type="fixed")
    _append(joint, "parent", link=host)
    _append(joint, "child", link=name)
    rpy = pin.rpy.matrixToRpy(in_host.rotation)
    _append(joint, "origin", xyz=" ".join(_fmt(v) for v in in_host.translation), rpy=" ".join(_fmt(v) for v in rpy))
    report["payload_link"] = name
