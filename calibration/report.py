"""Learned versus identified versus CAD inertial parameters: per body and per chain, with identifiability.

:func:`compare` puts side by side, for each body (mass, CoM) and each chain (mass, first moment, composite
rotational inertia at a reference configuration, base frame): the CAD value, the identified value, the truth
where known (simulation) and a learned model's value (any :class:`hybrid_felan.dynamics.Dynamics`; a
multi-robot model through ``for_robot``), the relative errors against the truth (or, without truth, against
the identified value) and the identifiability source of each. The result is a frozen :class:`Comparison`;
:meth:`Comparison.write` writes Markdown, JSON and PNG bar charts (matplotlib, Agg backend).

:func:`load_learned_model` reads ``FAMILY:DIR`` or ``DIR`` through ``hybrid_felan.models.load``;
:func:`load_truth` reads the truth from a simulated data set (``.npz``, its true-robot spec) or a JSON file
(body parameters or a true-robot spec).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybrid_felan.config import read_json, to_jsonable
from hybrid_felan.dynamics import is_dynamics
from hybrid_felan.errors import ConfigError, DatasetError
from hybrid_felan.robots import RobotModel

__all__ = ["compare", "Comparison", "BodyRow", "ChainRow", "ChainValues", "ChainErrors", "COLUMNS",
           "load_learned_model", "load_truth"]

COLUMNS = ("cad", "identified", "truth", "learned")
"""The value columns of a comparison, in order (``truth`` and ``learned`` only when given)."""


# ---------------------------------------------------------------------------------------------- rows
@dataclass(frozen=True)
class ChainValues:
    """Composite inertia of one chain in one column: mass kg, first moment (3,) kg·m and rotational inertia
    (3, 3) kg·m², base frame, at the comparison's reference configuration."""

    mass: float
    first_moment: tuple[float, ...]
    rotational_inertia: tuple[tuple[float, ...], ...]

    @classmethod
    def of(cls, ci) -> "ChainValues":
        """From a single-sample :class:`~hybrid_felan.robots.ChainInertia` (or a batch of one)."""
        return cls(float(np.asarray(ci.mass).reshape(-1)[0]),
                   tuple(np.asarray(ci.first_moment, float).reshape(-1, 3)[0].tolist()),
                   tuple(map(tuple, np.asarray(ci.rotational_inertia, float).reshape(-1, 3, 3)[0].tolist())))


@dataclass(frozen=True)
class ChainErrors:
    """Relative errors ``‖x − x_ref‖ / ‖x_ref‖`` of one column against the row's reference column."""

    mass: float
    first_moment: float
    rotational_inertia: float


@dataclass(frozen=True)
class BodyRow:
    """One body: CAD, identified and true mass (kg) and CoM (m, body frame), with where each came from.

    ``mass_source`` / ``com_source``: ``"data"``, ``"prior"`` (the data could not determine it) or
    ``"frozen (prior)"`` (not a free body); errors are identified − true and CAD − true (kg), None without truth.
    """

    body: str
    free: bool
    cad_mass: float
    identified_mass: float
    true_mass: float | None
    cad_com: tuple[float, ...]
    identified_com: tuple[float, ...]
    true_com: tuple[float, ...] | None
    mass_source: str
    com_source: str
    identified_mass_error: float | None
    cad_mass_error: float | None


@dataclass(frozen=True)
class ChainRow:
    """One chain (``"base"`` is the trunk): its values per column, errors against ``error_reference``."""

    chain: str
    values: dict
    errors: dict
    mass_source: str
    error_reference: str

    def value(self, column: str) -> ChainValues | None:
        """The column's values, None when the column (or this chain in the learned model) is absent."""
        return self.values.get(column)


@dataclass(frozen=True)
class Comparison:
    """CAD vs identified vs truth vs learned for one robot.

    Attributes
    ----------
    robot : str
    q_ref : (nq,) reference configuration of the chain quantities
    columns : the value columns present (a subset of :data:`COLUMNS`, in that order)
    bodies, chains : rows
    certificate_consistent : the identification's consistency certificate
    cad_consistency : CAD bodies not consistent with their geometry
    learned_model : description of the learned column's model, or None
    """

    robot: str
    q_ref: tuple[float, ...]
    columns: tuple[str, ...]
    bodies: tuple[BodyRow, ...]
    chains: tuple[ChainRow, ...]
    certificate_consistent: bool
    cad_consistency: tuple[str, ...]
    learned_model: str | None = None

    def chain(self, name: str) -> ChainRow:
        for row in self.chains:
            if row.chain == name:
                return row
        raise KeyError(f"no chain {name!r}; chains: {', '.join(r.chain for r in self.chains)}")

    def to_dict(self) -> dict:
        """JSON-able content (what ``comparison.json`` holds)."""
        return to_jsonable(self)

    def write(self, out) -> Path:
        """Write ``comparison.md``, ``comparison.json``, ``bodies.png`` and ``chains.png`` into ``out``."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        from hybrid_felan.io import atomic_write_text

        atomic_write_text(out / "comparison.json", json.dumps(self.to_dict(), indent=1))
        atomic_write_text(out / "comparison.md", _markdown(self))
        _plots(self, out)
        return out


# ---------------------------------------------------------------------------------------------- inputs
def load_learned_model(spec: str, cad: RobotModel):
    """The ``Dynamics`` view of robot ``cad.name`` of the model saved at ``FAMILY:DIR`` or ``DIR``.

    ``DIR`` is a folder written by ``model.save`` or the output folder of ``hybrid-felan train`` (its
    ``model/``). With ``FAMILY`` the saved family must match.

    Raises
    ------
    ConfigError
        No saved model there, another family, a model without the robot, or no ``Dynamics``.
    """
    from hybrid_felan.models import load, model_family

    family, sep, rest = str(spec).partition(":")
    if sep and family and "/" not in family and not Path(spec).exists():
        model_family(family)  # an unknown family lists the valid ones
        path = Path(rest)
    else:
        family, path = None, Path(spec)
    if not (path / "model.json").is_file() and (path / "model" / "model.json").is_file():
        path = path / "model"
    if not path.is_dir():
        raise ConfigError(f"learned model folder not found: {path}")
    model = load(path)
    if family is not None and model.family != family:
        raise ConfigError(f"{path} holds a model of family {model.family!r}, not {family!r}")
    view = model.for_robot(cad.name)
    if not is_dynamics(view):
        raise ConfigError(f"the {model.family!r} model in {path} does not meet the Dynamics protocol")
    return view


def load_truth(path, cad: RobotModel) -> np.ndarray:
    """(n_bodies, 10) true body parameters (payload merged) of ``cad``'s robot.

    ``path`` is a simulated data set (``.npz``: the truth is rebuilt from its true-robot spec), a JSON file
    ``{"parameters": (n_bodies, 10)}`` (a calibration truth) or a JSON true-robot spec (``TrueRobotSpec``).

    Raises
    ------
    ConfigError
        Missing file, a data set of another robot or without a true-robot spec, wrong shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"truth file not found: {path}")
    if path.suffix == ".npz":
        from hybrid_felan.sim.true_robot import true_robot_from_dataset

        try:
            true = true_robot_from_dataset(path)
        except DatasetError as err:
            raise ConfigError(f"--true {path}: {err}") from err
        if true.robot.name != cad.name:
            raise ConfigError(f"{path} is a data set of robot {true.robot.name!r}, not of {cad.name!r}")
        params = true.true_parameters()
    else:
        content = read_json(path, "truth file")
        if isinstance(content, dict) and "parameters" in content:
            params = np.asarray(content["parameters"], dtype=float)
        elif isinstance(content, dict) and "robot" in content:
            from hybrid_felan.sim.true_robot import TrueRobotSpec

            params = TrueRobotSpec.from_dict(content, where=f"true-robot spec {path}").build(cad).true_parameters()
        else:
            raise ConfigError(f"truth file {path} must hold {{'parameters': (n_bodies, 10)}} or a true-robot spec")
    if params.shape != (cad.n_bodies, 10):
        raise ConfigError(f"truth parameters of {path} must be ({cad.n_bodies}, 10), got {params.shape}")
    return params


# ---------------------------------------------------------------------------------------------- compare
def _flags(result) -> dict:
    return {f.name: f for f in result.identifiability.quantities}


def _rel(a: ChainValues, b: ChainValues) -> ChainErrors:
    def r(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        return float(np.linalg.norm(x - y) / max(np.linalg.norm(y), 1e-12))

    return ChainErrors(r(a.mass, b.mass), r(a.first_moment, b.first_moment),
                       r(a.rotational_inertia, b.rotational_inertia))


def _body_rows(cad: RobotModel, result, truth: np.ndarray | None) -> tuple[BodyRow, ...]:
    cad_p, id_p = cad.inertial_parameters(), result.robot_model(cad).inertial_parameters()
    flags = _flags(result)
    payload_body = result.payload_body if result.payload is not None else None
    payload_source = flags["payload.mass"].source if "payload.mass" in flags else "data"
    com = lambda p: tuple((p[1:4] / p[0]).tolist()) if p[0] > 0 else (0.0, 0.0, 0.0)  # noqa: E731
    rows = []
    for k, name in enumerate(cad.body_names):
        free = name in result.free.bodies
        sources = []
        for what in ("mass", "com"):
            f = flags.get(f"{name}.{what}")
            sources.append("frozen (prior)" if not free else (f.source if f else "data"))
        if k == payload_body:
            sources[0] += f" + payload ({payload_source})"
        true_mass = None if truth is None else float(truth[k, 0])
        rows.append(BodyRow(
            body=name, free=free, cad_mass=float(cad_p[k, 0]), identified_mass=float(id_p[k, 0]),
            true_mass=true_mass, cad_com=com(cad_p[k]), identified_com=com(id_p[k]),
            true_com=None if truth is None else com(truth[k]), mass_source=sources[0], com_source=sources[1],
            identified_mass_error=None if truth is None else float(id_p[k, 0]) - true_mass,
            cad_mass_error=None if truth is None else float(cad_p[k, 0]) - true_mass))
    return tuple(rows)


def _chain_rows(cad: RobotModel, result, columns: dict) -> tuple[ChainRow, ...]:
    flags = _flags(result)
    payload_body = result.payload_body if result.payload is not None else None
    payload_source = flags["payload.mass"].source if "payload.mass" in flags else "data"
    ref = "truth" if "truth" in columns else "identified"
    rows = []
    for chain in cad.all_chains:
        values = {k: ChainValues.of(ci[chain.name]) for k, ci in columns.items() if chain.name in ci}
        errors = {k: _rel(v, values[ref]) for k, v in values.items() if k != ref}
        f = flags.get(f"chain:{chain.name}.mass")
        source = f.source if f else "frozen (prior)"
        if payload_body is not None and payload_body in chain.body_indices:
            source += f" + payload ({payload_source})"
        rows.append(ChainRow(chain.name, values, errors, source, ref))
    return tuple(rows)


def compare(cad: RobotModel, result, *, truth: np.ndarray | None = None, learned=None,
            q_ref: np.ndarray | None = None, out: str | Path | None = None) -> Comparison:
    """Compare CAD, identified, true and learned inertial quantities of ``cad``'s robot.

    Parameters
    ----------
    cad : RobotModel
    result : CalibrationResult of ``cad``'s robot
    truth : (n_bodies, 10), optional
        True body parameters (payload merged).
    learned : Dynamics, optional
        Any object meeting :class:`hybrid_felan.dynamics.Dynamics` of this robot; a multi-robot model is
        asked for its ``for_robot(cad.name)`` view.
    q_ref : (nq,), optional
        Reference configuration of the chain quantities (default neutral).
    out : folder, optional
        Where :meth:`Comparison.write` writes the report.

    Raises
    ------
    ConfigError
        ``learned`` meets no ``Dynamics`` protocol or is of another size; ``truth`` of the wrong shape.
    """
    q_ref = cad.neutral() if q_ref is None else np.asarray(q_ref, dtype=float)
    if truth is not None and np.shape(truth) != (cad.n_bodies, 10):
        raise ConfigError(f"truth must be ({cad.n_bodies}, 10) body parameters, got {np.shape(truth)}")
    columns = {"cad": cad.chain_inertia(q_ref), "identified": result.robot_model(cad).chain_inertia(q_ref)}
    if truth is not None:
        columns["truth"] = cad.with_inertial_parameters(np.asarray(truth, float)).chain_inertia(q_ref)
    description = None
    if learned is not None:
        learned = _dynamics_of(learned, cad)
        columns["learned"] = learned.chain_inertia(q_ref)
        owner = getattr(learned, "model", learned)  # a RobotView's model
        description = getattr(owner, "family", None) or type(owner).__name__
    comparison = Comparison(
        robot=cad.name, q_ref=tuple(q_ref.tolist()), columns=tuple(k for k in COLUMNS if k in columns),
        bodies=_body_rows(cad, result, truth), chains=_chain_rows(cad, result, columns),
        certificate_consistent=bool(result.certificate.consistent),
        cad_consistency=tuple(result.cad_consistency.inconsistent_bodies), learned_model=description)
    if out is not None:
        comparison.write(out)
    return comparison


def _dynamics_of(model, cad: RobotModel):
    """The ``Dynamics`` of ``cad``'s robot in ``model`` (its ``for_robot`` view for a multi-robot model)."""
    if getattr(model, "multi_robot", False):
        model = model.for_robot(cad.name)
    if not is_dynamics(model):
        raise ConfigError(f"the learned model ({type(model).__name__}) does not meet the Dynamics protocol")
    if (model.nq, model.nv) != (cad.nq, cad.nv):
        raise ConfigError(f"the learned model has nq={model.nq}, nv={model.nv}; {cad.name} has nq={cad.nq}, "
                          f"nv={cad.nv}")
    return model


# ---------------------------------------------------------------------------------------------- output
def _fmt(x, spec=".4g"):
    return "—" if x is None else format(x, spec)


def _markdown(c: Comparison) -> str:
    keys = c.columns
    lines = [f"# Inertial parameters of `{c.robot}`: " + " vs ".join(keys), ""]
    if c.learned_model:
        lines += [f"Learned model: {c.learned_model}", ""]
    if c.cad_consistency:
        lines += [f"CAD bodies not physically consistent with their geometry: {', '.join(c.cad_consistency)}", ""]
    lines += ["## Bodies", "", "| body | CAD mass | identified | truth | error | source |", "|---|---|---|---|---|---|"]
    for b in c.bodies:
        lines.append(f"| {b.body} | {_fmt(b.cad_mass)} | {_fmt(b.identified_mass)} | {_fmt(b.true_mass)} | "
                     f"{_fmt(b.identified_mass_error)} | {b.mass_source} |")
    ref = c.chains[0].error_reference if c.chains else "identified"
    lines += ["", "## Chains (composite, base frame, at q_ref)", "",
              "| chain | " + " | ".join(f"{k} mass" for k in keys) + f" | mass source | errors vs {ref} |",
              "|---" * (len(keys) + 3) + "|"]
    for row in c.chains:
        errs = ", ".join(f"{k}: m {_fmt(e.mass, '.2%')}, I {_fmt(e.rotational_inertia, '.2%')}"
                         for k, e in row.errors.items())
        masses = " | ".join(_fmt(None if row.value(k) is None else row.value(k).mass) for k in keys)
        lines.append(f"| {row.chain} | {masses} | {row.mass_source} | {errs} |")
    lines += ["", "A quantity whose source is `prior` is not determined by the data: its value is the prior's.", ""]
    return "\n".join(lines)


def _bars(ax, labels, series: dict, title: str) -> None:
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(labels))
    for i, (k, vals) in enumerate(series.items()):
        ax.bar(x + i * width, [0.0 if v is None else v for v in vals], width, label=k)
    ax.set_xticks(x + 0.4 - width / 2)
    ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("mass [kg]")
    ax.set_title(title)
    ax.legend(fontsize=7)


def _plots(c: Comparison, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hybrid_felan.io import atomic_file

    bodies = {"cad": [b.cad_mass for b in c.bodies], "identified": [b.identified_mass for b in c.bodies]}
    if "truth" in c.columns:
        bodies["truth"] = [b.true_mass for b in c.bodies]
    chains = {k: [None if r.value(k) is None else r.value(k).mass for r in c.chains] for k in c.columns}
    for name, labels, series in (("bodies", [b.body for b in c.bodies], bodies),
                                 ("chains", [r.chain for r in c.chains], chains)):
        fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(labels)), 4))
        _bars(ax, labels, series, f"{c.robot}: {name} masses")
        fig.tight_layout()
        try:
            with atomic_file(out / f"{name}.png", "wb") as fh:
                fig.savefig(fh, format="png", dpi=100)
        finally:
            plt.close(fig)
