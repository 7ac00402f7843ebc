"""The generalised force a data set says was applied: the one target of models, metrics and calibration.

The equation of motion of a robot is ``H(q) ν̇ + nle(q, ν) + friction(ν) = Sᵀτ + push + Σ_c J_cᵀ f_c``; the
right-hand side is formed here once, from the fields a :class:`TrajectoryDataset` carries, together with
the rows for which it is exact. On a floating base without recorded contact forces (a real robot without
force sensors) only the rows that no contact can reach are exact: for an arm on a quadruped, the arm's rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import DatasetError

__all__ = ["GeneralizedForceTarget", "generalized_force_target", "contact_reachable_rows", "is_contact_free",
           "CONTACT_FREE_KEY"]

CONTACT_FREE_KEY = "contact_free"
"""Metadata key: ``True`` says no external contact acted on the robot (free-floating motion), so every row of
``Sᵀτ`` is exact without contact forces. Data sets of the ``free_floating`` simulator count as contact-free."""

_CONTACT_FREE_SIMULATORS = ("free_floating",)


@dataclass(frozen=True, eq=False)
class GeneralizedForceTarget:
    """The generalised force applied to the robot in each sample, and where it is known.

    Attributes
    ----------
    values : (N, nv)
        ``Sᵀτ + push + Σ_c J_cᵀ f_c`` in Pinocchio's convention (base rows: wrench in the base frame, N / N·m;
        joint rows: N·m).
    known_rows : (nv,) bool
        Rows for which ``values`` is the whole applied force (other rows miss unrecorded contact forces).
    source : str
        Human-readable account of what was summed and which rows are known, for outputs and logs.
    """

    values: np.ndarray
    known_rows: np.ndarray
    source: str

    def __post_init__(self):
        values = np.asarray(self.values, dtype=float)
        known = np.asarray(self.known_rows, dtype=bool)
        if values.ndim != 2 or known.shape != (values.shape[1],):
            raise DatasetError(f"target values must be (N, nv) and known_rows (nv,), got {values.shape}, {known.shape}")
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "known_rows", known)

    @property
    def known_indices(self) -> np.ndarray:
        """(n_known,) int: indices of the known rows."""
        return np.flatnonzero(self.known_rows)

    @property
    def all_known(self) -> bool:
        return bool(self.known_rows.all())

    def known_values(self) -> np.ndarray:
        """(N, n_known) the known rows of ``values``."""
        return self.values[:, self.known_rows]

    def to_dict(self) -> dict:
        """JSON summary (the rows and the source; not the values)."""
        return {"known_rows": self.known_indices.tolist(), "source": self.source}


def is_contact_free(dataset) -> bool:
    """True when the data set's metadata say no contact acted on the robot (:data:`CONTACT_FREE_KEY`, or a
    free-floating simulation; a concatenation when every part is)."""
    return _metadata_contact_free(dataset.metadata)


def _metadata_contact_free(meta: Mapping[str, Any]) -> bool:
    if meta.get(CONTACT_FREE_KEY) is True:
        return True
    if meta.get("simulator") in _CONTACT_FREE_SIMULATORS:
        return True
    parts = meta.get("concatenated")
    return bool(parts) and all(isinstance(p, Mapping) and _metadata_contact_free(p) for p in parts)


def _frame_rows(robot, frame: str) -> set[int]:
    """Velocity rows on the path from the root to ``frame``: the columns its Jacobian can have nonzero."""
    model = robot.model
    joint = model.frames[robot.frame_id(frame)].parentJoint
    rows: set[int] = set()
    for j in model.supports[joint]:
        if j == 0:
            continue
        start = model.joints[j].idx_v
        rows.update(range(start, start + model.joints[j].nv))
    return rows


def contact_reachable_rows(robot, frames=()) -> np.ndarray:
    """(nv,) bool: rows that a contact force on ``robot`` can reach.

    The union of the rows of the robot's ``contact_frames`` and of ``frames`` (their Jacobians' structurally
    nonzero columns); on a floating base the base rows always, since a contact anywhere reaches them.
    """
    reach = np.zeros(robot.nv, dtype=bool)
    for frame in (*robot.contact_frames, *frames):
        reach[sorted(_frame_rows(robot, frame))] = True
    if robot.floating_base:
        reach[:6] = True
    return reach


def _describe_rows(robot, rows: np.ndarray) -> str:
    """``rows 18-23 (chain 'arm')``: the rows grouped by the chains they belong to."""
    idx = np.flatnonzero(rows)
    spans = []
    for chain in robot.all_chains:
        inside = [i for i in idx if chain.v_slice.start <= i < chain.v_slice.stop]
        if not inside:
            continue
        span = f"{inside[0]}" if len(inside) == 1 else f"{inside[0]}-{inside[-1]}"
        whole = len(inside) == chain.nv
        spans.append(f"{span} ({'chain' if whole else 'part of chain'} {chain.name!r})")
    return ("row " if idx.size == 1 else "rows ") + ", ".join(spans)


def _add_contacts(dataset, robot, values: np.ndarray) -> None:
    """``values += Σ_c (J_c,linᵀ f_c + J_c,angᵀ m_c)`` for the data set's contact forces (world-aligned
    frame Jacobians; moments from ``extras['contact_moment']`` when present, (N, 6) wrenches carry their own)."""
    frames = list(dataset.contact_forces)
    moments = dataset.extras.get("contact_moment")
    if moments is not None and moments.shape != (len(values), len(frames), 3):
        raise DatasetError(f"extras['contact_moment'] has shape {moments.shape}, "
                           f"expected {(len(values), len(frames), 3)}")
    for k, frame in enumerate(frames):
        f = dataset.contact_forces[frame]
        jac = robot.frame_jacobian(dataset.q, frame, "local_world_aligned")  # (N, 6, nv)
        if f.shape[1] == 6:
            values += np.einsum("nkv,nk->nv", jac, f)
            continue
        values += np.einsum("nkv,nk->nv", jac[:, :3], f)
        if moments is not None:
            values += np.einsum("nkv,nk->nv", jac[:, 3:], moments[:, k])


def generalized_force_target(dataset, robot) -> GeneralizedForceTarget:
    """The generalised force applied in each sample of ``dataset``, and the rows where it is exact.

    ``values = Sᵀτ + push + Σ_c (J_c,linᵀ f_c + J_c,angᵀ m_c)``: the data set's ``tau``, the generalised
    force of a base push (extras ``push``, (N, nv)), and its contact forces ``f_c`` (world frame, at the
    contact frames' origins) with their moments ``m_c`` about those origins (extras ``contact_moment``,
    (N, n_contacts, 3) in the order of ``contact_forces``; (N, 6) wrenches ``[f, m]`` carry their own).
    The true robot's equation of motion is then ``rnea(q, v, a) + friction(v) = values``.

    Known rows: every row on a fixed base, when the data set carries contact forces (taken as all the
    external forces), or when it is contact-free (:func:`is_contact_free`); otherwise only the rows no
    contact reaches (:func:`contact_reachable_rows`).

    Parameters
    ----------
    dataset : TrajectoryDataset
    robot : RobotModel or None
        The data set's robot (Jacobians, floating base, chains); None only for data without contact forces,
        whose every row is then taken as measured.

    Raises
    ------
    DatasetError
        Contact forces but no robot, a ``push`` or ``contact_moment`` of the wrong shape, or data of another
        robot.
    """
    values = np.array(dataset.tau, dtype=float)
    terms = ["Sᵀτ"]
    if "push" in dataset.extras:
        push = np.asarray(dataset.extras["push"], dtype=float)
        if push.shape != values.shape:
            raise DatasetError(f"extras['push'] has shape {push.shape}, expected {values.shape}")
        values += push
        terms.append("push")
    if robot is None:
        if dataset.contact_forces:
            raise DatasetError("the data set has contact forces: pass its robot to form Sᵀτ + Σ J_cᵀ f_c")
        known = np.ones(values.shape[1], dtype=bool)
        return GeneralizedForceTarget(values, known, " + ".join(terms) + " (no robot given: every row taken as known)")
    if dataset.nv != robot.nv:
        raise DatasetError(f"data set has nv={dataset.nv}; robot {robot.name!r} has nv={robot.nv}")
    known = np.ones(robot.nv, dtype=bool)
    if dataset.contact_forces:
        _add_contacts(dataset, robot, values)
        frames = list(dataset.contact_forces)
        plural = "s" if len(frames) != 1 else ""
        terms.append(f"Σ J_cᵀ f_c ({len(frames)} contact frame{plural}: {', '.join(frames)})")
        source = " + ".join(terms)
    elif not robot.floating_base:
        source = " + ".join(terms) + " (fixed base: every row)"
    elif is_contact_free(dataset):
        source = " + ".join(terms) + " (contact-free data set: every row)"
    else:
        known = ~contact_reachable_rows(robot)
        rows = (f"only {_describe_rows(robot, known)} that no contact reaches" if known.any()
                else "a contact can reach every row, none is known")
        source = " + ".join(terms) + f"; no contact forces in the data set: {rows}"
    return GeneralizedForceTarget(values, known, source)
