"""Learned versus identified versus CAD inertial parameters: per body and per chain, with identifiability.

:func:`compare` puts side by side, for each body (mass, CoM) and each chain (mass, first moment, composite
rotational inertia at a reference configuration, base frame): the CAD value, the identified value, the truth
where known (simulation) and a learned model's value (any model answering ``chain_inertia(q)``), the errors
against the truth (or, without truth, against the identified value) and the identifiability flag of each.
It writes Markdown, JSON and PNG bar charts (matplotlib, Agg backend).

Learned models plug in through loaders registered by family name (``register_learned_loader``): a loader
takes ``(path, cad)`` and returns a model with ``chain_inertia``. The built-in ``nominal`` loader reads a
JSON file ``{"parameters": (n_bodies, 10)}`` and wraps ``NominalModel`` — a stand-in until the learned
families register theirs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from hybrid_felan.errors import ConfigError, unknown_name_error
from hybrid_felan.models import NominalModel
from hybrid_felan.robots import RobotModel

__all__ = ["compare", "LEARNED_LOADERS", "register_learned_loader", "load_learned_model", "load_truth"]

LEARNED_LOADERS: dict[str, Callable] = {}


def register_learned_loader(family: str, loader: Callable) -> None:
    """Register ``loader(path, cad) -> model`` for ``--model family:path``."""
    LEARNED_LOADERS[family] = loader


def _nominal_loader(path, cad: RobotModel):
    d = json.loads(Path(path).read_text())
    params = np.asarray(d["parameters"], dtype=float)
    return NominalModel(cad.with_inertial_parameters(params))


register_learned_loader("nominal", _nominal_loader)


def load_learned_model(spec: str, cad: RobotModel):
    """A learned model from ``family:path``.

    Raises
    ------
    ConfigError
        Malformed spec, unknown family, missing file.
    """
    family, sep, path = spec.partition(":")
    if not sep:
        raise ConfigError(f"learned model must be given as FAMILY:PATH, got {spec!r}")
    if family not in LEARNED_LOADERS:
        raise unknown_name_error("learned model family", family, LEARNED_LOADERS, ConfigError)
    if not Path(path).exists():
        raise ConfigError(f"learned model file not found: {path}")
    return LEARNED_LOADERS[family](path, cad)


def load_truth(path, cad: RobotModel) -> np.ndarray:
    """(n_bodies, 10) true parameters from a JSON ``{"parameters": …}`` (payload merged)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"truth file not found: {path}")
    params = np.asarray(json.loads(path.read_text())["parameters"], dtype=float)
    if params.shape != (cad.n_bodies, 10):
        raise ConfigError(f"truth parameters must be ({cad.n_bodies}, 10), got {params.shape}")
    return params


def _chain_values(ci) -> dict:
    return {"mass": float(np.asarray(ci.mass).reshape(-1)[0]),
            "first_moment": np.asarray(ci.first_moment).reshape(-1, 3)[0].tolist(),
            "rotational_inertia": np.asarray(ci.rotational_inertia).reshape(-1, 3, 3)[0].tolist()}


def _rel(a, b) -> float | None:
    if a is None or b is None:
        return None
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


def compare(cad: RobotModel, result, *, truth: np.ndarray | None = None, learned=None, q_ref: np.ndarray | None = None,
            out: str | Path | None = None) -> dict:
    """Compare CAD, identified, true and learned inertial quantities.

    Parameters
    ----------
    cad : RobotModel
    result : CalibrationResult
    truth : (n_bodies, 10), optional
        True parameters (payload merged).
    learned : model with ``chain_inertia(q)``, optional
    q_ref : (nq,), optional
        Reference configuration of the chain quantities (default neutral).
    out : folder, optional
        Writes ``comparison.md``, ``comparison.json``, ``bodies.png``, ``chains.png``.

    Returns
    -------
    dict with ``bodies`` and ``chains`` rows.
    """
    q_ref = cad.neutral() if q_ref is None else np.asarray(q_ref, dtype=float)
    ident = result.robot_model(cad)
    cad_p, id_p = cad.inertial_parameters(), ident.inertial_parameters()
    flags = {q["name"]: q for q in result.identifiability["quantities"]}
    payload_body = result.payload_body if result.payload is not None else None
    payload_source = flags["payload.mass"]["source"] if "payload.mass" in flags else "data"
    bodies = []
    for k, name in enumerate(cad.body_names):
        free = name in result.free.bodies
        row = {"body": name, "free": free, "cad_mass": float(cad_p[k, 0]), "identified_mass": float(id_p[k, 0]),
               "true_mass": None if truth is None else float(truth[k, 0]),
               "cad_com": (cad_p[k, 1:4] / cad_p[k, 0]).tolist(), "identified_com": (id_p[k, 1:4] / id_p[k, 0]).tolist(),
               "true_com": None if truth is None else (truth[k, 1:4] / truth[k, 0]).tolist()}
        f = flags.get(f"{name}.mass")
        row["mass_source"] = "frozen (prior)" if not free else (f["source"] if f else "data")
        if k == payload_body:
            row["mass_source"] += f" + payload ({payload_source})"
        fc = flags.get(f"{name}.com")
        row["com_source"] = "frozen (prior)" if not free else (fc["source"] if fc else "data")
        ref = row["true_mass"]
        row["identified_mass_error"] = None if ref is None else row["identified_mass"] - ref
        row["cad_mass_error"] = None if ref is None else row["cad_mass"] - ref
        bodies.append(row)
    models = {"cad": cad.chain_inertia(q_ref), "identified": ident.chain_inertia(q_ref)}
    if truth is not None:
        models["truth"] = cad.with_inertial_parameters(truth).chain_inertia(q_ref)
    if learned is not None:
        models["learned"] = learned.chain_inertia(q_ref[None, :])
    chains = []
    for chain in cad.all_chains:
        row = {"chain": chain.name}
        for key, ci in models.items():
            row[key] = _chain_values(ci[chain.name])
        ref_key = "truth" if "truth" in models else "identified"
        for key in models:
            if key == ref_key:
                continue
            for q in ("mass", "first_moment", "rotational_inertia"):
                row[f"{key}_{q}_rel_error"] = _rel(row[key][q], row[ref_key][q])
        f = flags.get(f"chain:{chain.name}.mass")
        row["mass_source"] = f["source"] if f else "frozen (prior)"
        if payload_body is not None and payload_body in chain.body_indices:
            row["mass_source"] += f" + payload ({payload_source})"
        row["error_reference"] = ref_key
        chains.append(row)
    report = {"robot": cad.name, "q_ref": q_ref.tolist(), "bodies": bodies, "chains": chains,
              "certificate_consistent": result.certificate.consistent,
              "cad_consistency": result.cad_consistency.get("inconsistent_bodies", [])}
    if out is not None:
        _write(report, Path(out), list(models))
    return report


def _fmt(x, spec=".4g"):
    return "—" if x is None else format(x, spec)


def _write(report: dict, out: Path, keys) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "comparison.json").write_text(json.dumps(report, indent=1))
    lines = [f"# Inertial parameters of `{report['robot']}`: CAD vs identified vs truth vs learned", ""]
    if report["cad_consistency"]:
        lines += [f"CAD bodies not physically consistent with their geometry: {', '.join(report['cad_consistency'])}", ""]
    lines += ["## Bodies", "", "| body | CAD mass | identified | truth | error | source |", "|---|---|---|---|---|---|"]
    for b in report["bodies"]:
        lines.append(f"| {b['body']} | {_fmt(b['cad_mass'])} | {_fmt(b['identified_mass'])} | {_fmt(b['true_mass'])} | "
                     f"{_fmt(b['identified_mass_error'])} | {b['mass_source']} |")
    lines += ["", "## Chains (composite, base frame, at q_ref)", "",
              "| chain | " + " | ".join(f"{k} mass" for k in keys) + " | mass source | errors vs " +
              report["chains"][0]["error_reference"] + " |", "|---" * (len(keys) + 3) + "|"]
    for c in report["chains"]:
        errs = ", ".join(f"{k}: m {_fmt(c.get(f'{k}_mass_rel_error'), '.2%')}, I "
                         f"{_fmt(c.get(f'{k}_rotational_inertia_rel_error'), '.2%')}" for k in keys
                         if f"{k}_mass_rel_error" in c)
        lines.append(f"| {c['chain']} | " + " | ".join(_fmt(c[k]["mass"]) for k in keys) + f" | {c['mass_source']} | {errs} |")
    lines += ["", "A quantity whose source is `prior` is not determined by the data: its value is the prior's.", ""]
    (out / "comparison.md").write_text("\n".join(lines))
    for name, rows, label, getter in (
        ("bodies", report["bodies"], "body", lambda r, k: r.get(f"{'identified' if k == 'identified' else k}_mass")),
        ("chains", report["chains"], "chain", lambda r, k: r[k]["mass"] if k in r else None),
    ):
        fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(rows)), 4))
        ks = ["cad", "identified", "true" if name == "bodies" else "truth", "learned"]
        ks = [k for k in ks if any(getter(r, k) is not None for r in rows)]
        width = 0.8 / max(len(ks), 1)
        x = np.arange(len(rows))
        for i, k in enumerate(ks):
            vals = [getter(r, k) or 0.0 for r in rows]
            ax.bar(x + i * width, vals, width, label=k)
        ax.set_xticks(x + 0.4 - width / 2)
        ax.set_xticklabels([r[label] for r in rows], rotation=60, ha="right", fontsize=7)
        ax.set_ylabel("mass [kg]")
        ax.set_title(f"{report['robot']}: {name} masses")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=100)
        plt.close(fig)
