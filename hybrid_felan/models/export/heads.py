"""The per-joint heads' formula (:mod:`hybrid_felan.models.joint_heads`), torch-free for the exported evaluators.

Per actuated joint, with ``H`` harmonics and ``s(q̇) = tanh(q̇ / v_c)``: the potential head
``k q + Σ_h (a_h cos(h q) + b_h sin(h q))``, the offset ``c`` and the position-dependent friction
``s(q̇) Σ_h (α_h cos(h q) + β_h sin(h q))``.
"""

from __future__ import annotations

import numpy as np

from ...conventions import COULOMB_VELOCITY_SCALE

__all__ = ["HEAD_NAMES", "head_features", "joint_heads_torque"]

HEAD_NAMES = ("potential", "offset", "position_friction")


def head_features(q, harmonics: int, lib=np):
    """``[cos(h q), sin(h q)]`` for ``h = 1 … harmonics``: (…, n, 2H) of joint positions ``q`` (…, n).

    ``lib`` is ``numpy`` or ``torch`` (the same formula for the model and its exported evaluator).
    """
    if lib is np:
        phase = q[..., None] * np.arange(1, harmonics + 1, dtype=float)
        return np.concatenate([np.cos(phase), np.sin(phase)], -1)
    phase = q[..., None] * lib.arange(1, harmonics + 1, dtype=q.dtype)
    return lib.cat([lib.cos(phase), lib.sin(phase)], -1)


def joint_heads_torque(q, v, coefficients: dict, harmonics: int, lib=np) -> dict:
    """N·m per head (…, n) at joint positions ``q`` and velocities ``v`` (…, n).

    ``coefficients`` holds what is on: ``spring`` (n,), ``potential`` (n, 2H), ``offset`` (n,),
    ``position_friction`` (n, 2H). The result has one entry per head in :data:`HEAD_NAMES` that is on.
    """
    out = {}
    feats = None
    if "potential" in coefficients or "position_friction" in coefficients:
        feats = head_features(q, harmonics, lib)
    if "potential" in coefficients:
        out["potential"] = coefficients["spring"] * q + (feats * coefficients["potential"]).sum(-1)
    if "offset" in coefficients:
        out["offset"] = coefficients["offset"] + 0.0 * q
    if "position_friction" in coefficients:
        sign = lib.tanh(v / COULOMB_VELOCITY_SCALE)
        out["position_friction"] = sign * (feats * coefficients["position_friction"]).sum(-1)
    return out
