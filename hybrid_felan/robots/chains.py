"""Kinematic chains: the subtrees hanging off the floating base (or the whole fixed-base arm).

Joints in different chains are coupled only through the base, so the mass matrix has exact zero blocks
between chains (branch-induced sparsity, first seed eq. 3-4).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import pinocchio as pin

from ..errors import RobotModelError

__all__ = ["Chain", "detect_chains"]


@dataclass(frozen=True)
class Chain:
    """One kinematic chain (or the floating base).

    Attributes
    ----------
    name : str
        "FL", "RR", "arm", ... or "base".
    joint_names : tuple of str
        Pinocchio joint names, in Pinocchio's (depth-first) order.
    joint_ids : tuple of int
        Pinocchio joint ids; the body of joint ``j`` is body ``j`` and its inertial parameters are block
        ``j - 1`` of :meth:`RobotModel.inertial_parameters`.
    q_slice, v_slice : slice
        Contiguous index ranges of the chain in ``q`` and ``ν``.
    """

    name: str
    joint_names: tuple[str, ...]
    joint_ids: tuple[int, ...]
    q_slice: slice
    v_slice: slice

    @property
    def nq(self) -> int:
        return self.q_slice.stop - self.q_slice.start

    @property
    def nv(self) -> int:
        return self.v_slice.stop - self.v_slice.start

    @property
    def body_indices(self) -> tuple[int, ...]:
        """Row indices of the chain's bodies in ``RobotModel.inertial_parameters()``."""
        return tuple(j - 1 for j in self.joint_ids)


def _subtree(model: pin.Model, root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        children.setdefault(model.parents[j], []).append(j)
    out, stack = [], [root]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(children.get(j, [])))
    return sorted(out)


def _slices(model: pin.Model, joint_ids: list[int], name: str) -> tuple[slice, slice]:
    iq = [k for j in joint_ids for k in range(model.idx_qs[j], model.idx_qs[j] + model.nqs[j])]
    iv = [k for j in joint_ids for k in range(model.idx_vs[j], model.idx_vs[j] + model.nvs[j])]
    for idx, what in ((iq, "q"), (iv, "v")):
        if idx != list(range(idx[0], idx[-1] + 1)):
            raise RobotModelError(f"chain {name!r} is not contiguous in {what}: indices {idx}")
    return slice(iq[0], iq[-1] + 1), slice(iv[0], iv[-1] + 1)


def _chain_name(joint_names: list[str], taken: set[str], n_roots: int) -> str:
    prefix = os.path.commonprefix(joint_names)
    short = prefix.split("_")[0] if "_" in prefix else ""
    if n_roots == 1:
        name = "arm"
    elif short and len(short) <= 3 and short.isupper():
        name = short
    else:
        name = "arm" if "arm" not in taken else f"chain_{joint_names[0]}"
    if name in taken:
        name = f"{name}_{joint_names[0]}"
    return name


def detect_chains(model: pin.Model, floating_base: bool) -> tuple[Chain | None, tuple[Chain, ...]]:
    """Split a Pinocchio model into its base and its chains.

    Parameters
    ----------
    model : pin.Model
        The model; with a floating base its joint 1 must be the free flyer.
    floating_base : bool
        Whether joint 1 is the floating base.

    Returns
    -------
    base : Chain or None
        The floating base (joint 1, 7 q / 6 v), or None for a fixed base.
    chains : tuple of Chain
        The subtrees under the base (fixed base: one chain with every joint).

    Raises
    ------
    RobotModelError
        If a chain is not contiguous in q / v (it always is for a depth-first Pinocchio model).
    """
    if floating_base:
        if model.njoints < 2 or model.nvs[1] != 6:
            raise RobotModelError("floating_base=True but joint 1 is not a 6-DOF free flyer")
        base = Chain("base", (model.names[1],), (1,), slice(0, 7), slice(0, 6))
        roots = [j for j in range(2, model.njoints) if model.parents[j] == 1]
    else:
        ids = list(range(1, model.njoints))
        qs, vs = _slices(model, ids, "arm")
        return None, (Chain("arm", tuple(model.names[j] for j in ids), tuple(ids), qs, vs),)
    chains: list[Chain] = []
    taken: set[str] = set()
    for root in roots:
        ids = _subtree(model, root)
        names = [model.names[j] for j in ids]
        name = _chain_name(names, taken, len(roots))
        taken.add(name)
        qs, vs = _slices(model, ids, name)
        chains.append(Chain(name, tuple(names), tuple(ids), qs, vs))
    return base, tuple(chains)
