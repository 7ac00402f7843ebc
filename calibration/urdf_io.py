"""Write a calibrated URDF: the original XML with edited ``<inertial>`` elements, as a new file.

Pinocchio merges the links joined by fixed (and locked) joints into one body per joint, so a body's
identified parameters do not map to one URDF link. The change ``Δ = π_identified − π_prior`` of each body (in
its joint frame) is added to the heaviest URDF link of that body (transformed into the link's frame); every
other link keeps its CAD inertial. A payload becomes a new link on a fixed joint at its frame (or, with
``payload_as="merge"``, is added to the inertial of the link that carries the frame). Reloading the file with
Pinocchio (same root joint and locked joints) reproduces the identified parameters to rounding (1e-9 tested).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from hybrid_felan.conventions import (
    N_INERTIAL, mass_com_inertia_from_parameters, parameters_from_mass_com_inertia, pseudo_inertia,
)
from hybrid_felan.errors import ConfigError, RobotModelError
from hybrid_felan.robots import RobotModel

from .regressor import payload_map

__all__ = ["write_calibrated_urdf", "read_link_inertials", "URDFWriteReport"]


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
    """Parameters (10,) of every link of a URDF, in its link frame."""
    root = ET.parse(path).getroot()
    return {link.get("name"): _link_parameters(link) for link in root.findall("link")}


def _set_inertial(link: ET.Element, pi: np.ndarray) -> None:
    mass, com, inertia = mass_com_inertia_from_parameters(pi)
    inertial = link.find("inertial")
    if inertial is None:
        inertial = ET.SubElement(link, "inertial")
    for child in list(inertial):
        inertial.remove(child)
    ET.SubElement(inertial, "origin", xyz=" ".join(_fmt(c) for c in com), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=_fmt(mass))
    ET.SubElement(inertial, "inertia", ixx=_fmt(inertia[0, 0]), ixy=_fmt(inertia[0, 1]), ixz=_fmt(inertia[0, 2]),
                  iyy=_fmt(inertia[1, 1]), iyz=_fmt(inertia[1, 2]), izz=_fmt(inertia[2, 2]))


class URDFWriteReport(dict):
    """What was written: ``path``, ``edited_links`` {body: link}, ``payload_link``, ``warnings``."""


def _absolute_meshes(root: ET.Element, folder: Path) -> None:
    for mesh in root.iter("mesh"):
        name = mesh.get("filename", "")
        if name and "://" not in name and not Path(name).is_absolute():
            mesh.set("filename", str((folder / name).resolve()))


def write_calibrated_urdf(result, cad: RobotModel, path, *, payload_as: str = "link",
                          payload_link: str = "calibrated_payload") -> URDFWriteReport:
    """Write the calibrated URDF of a :class:`CalibrationResult` as a new file.

    Parameters
    ----------
    result : CalibrationResult
    cad : RobotModel
        The model the calibration was made on (its URDF is the template; it is never overwritten).
    path : path
        The new file.
    payload_as : {"link", "merge"}
        A payload as a new fixed link at its frame, or added to the inertial of the link carrying the frame.

    Raises
    ------
    ConfigError
        ``path`` is the input URDF, the robot has no URDF, or a bad ``payload_as``.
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
    tree = ET.parse(src)
    root = tree.getroot()
    links = {link.get("name"): link for link in root.findall("link")}
    model = cad.model
    report = URDFWriteReport(path=str(dst), edited_links={}, payload_link=None, warnings=[])
    identified = result.parameters
    cad_params = cad.inertial_parameters()
    for k, body in enumerate(cad.body_names):
        delta = identified[k] - cad_params[k]
        if not np.any(delta != 0.0):
            continue
        j = k + 1
        candidates = [f for f in model.frames if f.parentJoint == j and f.type == pin.FrameType.BODY
                      and f.name in links]
        if not candidates:
            raise RobotModelError(f"no URDF link found for body {body!r}")
        target = max(candidates, key=lambda f: _link_parameters(links[f.name])[0])
        to_link = payload_map(pin.SE3(target.placement).inverse())
        new = _link_parameters(links[target.name]) + to_link @ delta
        if new[0] <= 0 or np.linalg.eigvalsh(pseudo_inertia(new)).min() < -1e-12:
            report["warnings"].append(
                f"link {target.name!r} (body {body}) alone is not physically consistent after the edit; the body "
                f"as a whole is (Pinocchio merges it with its fixed children)")
        if new[0] <= 0:
            raise ConfigError(f"cannot write body {body!r}: link {target.name!r} would get mass {new[0]:.4g} <= 0")
        _set_inertial(links[target.name], new)
        report["edited_links"][body] = target.name
    if result.layout.payload_frame is not None and result.payload is not None:
        fid = cad.frame_id(result.layout.payload_frame)
        frame = model.frames[fid]
        j = frame.parentJoint
        candidates = [f for f in model.frames if f.parentJoint == j and f.type == pin.FrameType.BODY and f.name in links]
        host = next((f for f in candidates if f.name == frame.name), None) or max(
            candidates, key=lambda f: _link_parameters(links[f.name])[0])
        in_host = pin.SE3(host.placement).inverse() * pin.SE3(frame.placement)
        if payload_as == "merge":
            new = _link_parameters(links[host.name]) + payload_map(in_host) @ result.payload
            _set_inertial(links[host.name], new)
            report["payload_link"] = host.name
        else:
            name = payload_link
            while name in links:
                name += "_"
            link = ET.SubElement(root, "link", name=name)
            _set_inertial(link, result.payload)
            joint = ET.SubElement(root, "joint", name=f"{name}_joint", type="fixed")
            ET.SubElement(joint, "parent", link=host.name)
            ET.SubElement(joint, "child", link=name)
            rpy = pin.rpy.matrixToRpy(in_host.rotation)
            ET.SubElement(joint, "origin", xyz=" ".join(_fmt(v) for v in in_host.translation),
                          rpy=" ".join(_fmt(v) for v in rpy))
            report["payload_link"] = name
    _absolute_meshes(root, src.parent)
    dst.parent.mkdir(parents=True, exist_ok=True)
    from hybrid_felan.io import atomic_file

    with atomic_file(dst, "wb") as fh:
        tree.write(fh, encoding="utf-8", xml_declaration=True)
    return report
