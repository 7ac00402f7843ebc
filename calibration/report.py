"""Learned versus identified versus CAD inertial parameters: per body and per chain, with identifiability.

:func:`compare` puts side by side, for each body (mass, CoM) and each chain (mass, first moment, composite
rotational inertia at a reference configuration, base frame): the CAD value, the identified value, the truth
where known (simulation) and a learned model's value (any :class:`hybrid_felan.dynamics.Dynamics`; a
multi-robot model through ``for_robot``), the relative errors against the truth (or, without truth, against
CAD), the identified standard deviations and the identifiability source of each. The result is a frozen
:class:`Comparison`; :meth:`Comparison.write` writes Markdown (units in every header, a summary of the largest
errors) and JSON, and :func:`figures` the PNG charts: errors in % with the identified std as error bars, values
that came from the prior hatched, missing values marked "n/a" (matplotlib, Agg backend).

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

__all__ = ["compare", "Comparison", "BodyRow", "ChainRow", "ChainValues", "ChainErrors", "COLUMNS", "Series",
           "figures", "panels", "from_prior", "source_label", "load_learned_model", "load_truth"]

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
    ``"frozen (prior)"`` (not a free body), with ``" + payload (SOURCE)"`` on the payload's carrier; errors are
    identified − true and CAD − true (kg), None without truth. ``identified_mass_std`` (kg) is the identified
    mass's standard deviation from the residual noise, None where the calibration gives none (a value from the
    prior, or a carrier whose own mass and payload were both free).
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
    identified_mass_std: float | None = None


@dataclass(frozen=True)
class ChainRow:
    """One chain (``"base"`` is the trunk): its values per column, errors against ``error_reference``.

    ``error_reference`` is ``"truth"`` when the truth is known, else ``"cad"``; ``mass_std`` (kg) is the
    identified chain mass's standard deviation, None where the calibration gives none.
    """

    chain: str
    values: dict
    errors: dict
    mass_source: str
    error_reference: str
    mass_std: float | None = None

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
        """Write ``comparison.md``, ``comparison.json``, ``bodies.png`` and ``chains.png`` into ``out``
        (each atomically); the charts are :func:`figures`."""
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
        std = _std(flags.get(f"{name}.mass")) if free else None
        if k == payload_body:
            sources[0] += f" + payload ({payload_source})"
            # the carrier's mass is its own plus the payload's: one std only when one of them is free
            std = None if free else _std(flags.get("payload.mass"))
        true_mass = None if truth is None else float(truth[k, 0])
        rows.append(BodyRow(
            body=name, free=free, cad_mass=float(cad_p[k, 0]), identified_mass=float(id_p[k, 0]),
            true_mass=true_mass, cad_com=com(cad_p[k]), identified_com=com(id_p[k]),
            true_com=None if truth is None else com(truth[k]), mass_source=sources[0], com_source=sources[1],
            identified_mass_error=None if truth is None else float(id_p[k, 0]) - true_mass,
            cad_mass_error=None if truth is None else float(cad_p[k, 0]) - true_mass, identified_mass_std=std))
    return tuple(rows)


def _std(flag) -> float | None:
    """The flag's std when the data determined the quantity (None for a prior value or no flag)."""
    if flag is None or not flag.identified or flag.std is None or not np.isfinite(flag.std):
        return None
    return float(flag.std)


def _chain_rows(cad: RobotModel, result, columns: dict) -> tuple[ChainRow, ...]:
    flags = _flags(result)
    payload_body = result.payload_body if result.payload is not None else None
    payload_source = flags["payload.mass"].source if "payload.mass" in flags else "data"
    ref = "truth" if "truth" in columns else "cad"
    rows = []
    for chain in cad.all_chains:
        values = {k: ChainValues.of(ci[chain.name]) for k, ci in columns.items() if chain.name in ci}
        errors = {k: _rel(v, values[ref]) for k, v in values.items() if k != ref}
        f = flags.get(f"chain:{chain.name}.mass")
        source = f.source if f else "frozen (prior)"
        std = _std(f)
        if payload_body is not None and payload_body in chain.body_indices:
            source += f" + payload ({payload_source})"
            std = None if f else _std(flags.get("payload.mass"))
        rows.append(ChainRow(chain.name, values, errors, source, ref, std))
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
COLUMN_LABELS = {"cad": "CAD", "identified": "identified", "truth": "truth", "learned": "learned"}
_COLOURS = {"cad": "C0", "identified": "C1", "truth": "C2", "learned": "C3"}


def _fmt(x, spec=".4g"):
    return "—" if x is None or not np.isfinite(x) else format(x, spec)


def _split_source(source: str) -> tuple[str, str | None]:
    """``"frozen (prior) + payload (data)"`` -> ``("frozen (prior)", "data")``."""
    base, sep, rest = source.partition(" + payload (")
    return base, (rest.rstrip(")") if sep else None)


def from_prior(source: str) -> bool:
    """Whether a reported value with this source came (at least partly) from the prior rather than the data.

    ``"prior"`` (free, not identified), ``"frozen (prior)"`` (not free) and any part ``payload (prior)`` are;
    ``"data"`` and ``"frozen (prior) + payload (data)"`` (the prior's body plus an identified payload) are not.
    """
    base, payload = _split_source(source)
    return base == "prior" or payload == "prior" or (base == "frozen (prior)" and payload is None)


def source_label(source: str) -> str:
    """A source spelled out for a reader: ``"data"``, ``"not identified"`` (free, but the data fix only
    combinations with other parameters: the value depends on the prior), ``"from prior (not free)"``, each with
    ``" + payload from data"`` / ``" + payload not identified"`` on the payload's carrier."""
    base, payload = _split_source(source)
    text = {"data": "data", "prior": "not identified", "frozen (prior)": "from prior (not free)"}.get(base, base)
    if payload is not None:
        text += " + payload " + ("from data" if payload == "data" else "not identified")
    return text


def _short_label(source: str) -> str:
    """``"data"``, ``"not identified"`` or ``"from prior"``: the three disjoint kinds the footnote counts."""
    if not from_prior(source):
        return "data"
    base, payload = _split_source(source)
    return "not identified" if base == "prior" or payload == "prior" else "from prior"


def _pct(x, ref) -> float | None:
    """Signed relative error 100 (x − ref) / |ref| in %, None when either is missing or ref is 0."""
    if x is None or ref is None or not np.isfinite(x) or not np.isfinite(ref) or ref == 0:
        return None
    return float(100.0 * (x - ref) / abs(ref))


def _com_error_mm(com, ref) -> float | None:
    """‖com − ref‖ in mm, None when either is missing."""
    if com is None or ref is None:
        return None
    d = np.linalg.norm(np.subtract(com, ref))
    return float(1e3 * d) if np.isfinite(d) else None


def _body_reference(c: Comparison) -> str:
    return "truth" if "truth" in c.columns else "cad"


def _body_value(b: BodyRow, column: str) -> float | None:
    return {"cad": b.cad_mass, "identified": b.identified_mass, "truth": b.true_mass}[column]


def _body_com(b: BodyRow, column: str):
    return {"cad": b.cad_com, "identified": b.identified_com, "truth": b.true_com}[column]


def _identified_cell(value, std, source: str) -> str:
    cell = _fmt(value) + ("" if std is None else f" ± {std:.2g}")
    return cell + ("" if not from_prior(source) else f" ({_short_label(source)})")


def _markdown(c: Comparison) -> str:
    keys = c.columns
    ref = _body_reference(c)
    ref_name = COLUMN_LABELS[ref]
    chain_ref = c.chains[0].error_reference if c.chains else ref
    lines = [f"# Inertial parameters of `{c.robot}`: " + " vs ".join(COLUMN_LABELS[k] for k in keys), ""]
    lines += [_summary(c), ""]
    if c.learned_model:
        lines += [f"Learned model: {c.learned_model}", ""]
    verdict = "consistent" if c.certificate_consistent else "NOT consistent"
    lines += [f"Consistency certificate of the identification: {verdict}.", ""]
    if c.cad_consistency:
        lines += [f"CAD bodies not physically consistent with their geometry: {', '.join(c.cad_consistency)}", ""]
    # bodies
    err_cols = [k for k in ("cad", "identified") if k != ref]
    head = ["body", "CAD mass [kg]", "identified mass [kg] (± 1 std)"]
    if "truth" in keys:
        head.append("true mass [kg]")
    head += [f"{COLUMN_LABELS[k]} mass error vs {ref_name} [%]" for k in err_cols]
    head += [f"{COLUMN_LABELS[k]} CoM error vs {ref_name} [mm]" for k in err_cols]
    head += ["mass source", "CoM source"]
    lines += ["## Bodies", "", "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for b in c.bodies:
        cells = [b.body, _fmt(b.cad_mass), _identified_cell(b.identified_mass, b.identified_mass_std, b.mass_source)]
        if "truth" in keys:
            cells.append(_fmt(b.true_mass))
        cells += [_fmt(_pct(_body_value(b, k), _body_value(b, ref)), ".3g") for k in err_cols]
        cells += [_fmt(_com_error_mm(_body_com(b, k), _body_com(b, ref)), ".3g") for k in err_cols]
        cells += [source_label(b.mass_source), source_label(b.com_source)]
        lines.append("| " + " | ".join(cells) + " |")
    # chains: masses, then the composite values of each column, then the errors of each column
    lines += ["", "## Chains (composite, base frame, at q_ref)", "", "### Chain masses [kg]", "",
              "| chain | " + " | ".join(_chain_mass_header(k) for k in keys) + " | mass source |",
              "|---" * (len(keys) + 2) + "|"]
    for row in c.chains:
        masses = []
        for k in keys:
            v = row.value(k)
            if v is None:
                masses.append("n/a")
            elif k == "identified":
                masses.append(_identified_cell(v.mass, row.mass_std, row.mass_source))
            else:
                masses.append(_fmt(v.mass))
        lines.append(f"| {row.chain} | " + " | ".join(masses) + f" | {source_label(row.mass_source)} |")
    head = ["chain", "column", "mass [kg]", "CoM x [m]", "CoM y [m]", "CoM z [m]", "Ixx [kg·m²]", "Iyy [kg·m²]",
            "Izz [kg·m²]", "Ixy [kg·m²]", "Ixz [kg·m²]", "Iyz [kg·m²]"]
    lines += ["", "### Chain centres of mass [m] and rotational inertias about the base-frame origin [kg·m²]", "",
              "| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for row in c.chains:
        for k in keys:
            v = row.value(k)
            if v is None:
                cells = ["n/a"] * (len(head) - 2)
            else:
                com = np.asarray(v.first_moment) / v.mass if v.mass else np.full(3, np.nan)
                inertia = np.asarray(v.rotational_inertia)
                cells = [_fmt(v.mass), *(_fmt(x) for x in com),
                         *(_fmt(inertia[i, j]) for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)))]
            lines.append(f"| {row.chain} | {COLUMN_LABELS[k]} | " + " | ".join(cells) + " |")
    err_keys = [k for k in keys if k != chain_ref]
    lines += ["", f"### Chain errors vs {COLUMN_LABELS[chain_ref]} [%]", "",
              "| chain | column | mass error [%] | first-moment error [%] | rotational-inertia error [%] |",
              "|---|---|---|---|---|"]
    for row in c.chains:
        for k in err_keys:
            e = row.errors.get(k)
            cells = ["n/a"] * 3 if e is None else [
                _fmt(_pct(row.value(k).mass, row.value(chain_ref).mass), ".3g"),
                _fmt(100 * e.first_moment, ".3g"), _fmt(100 * e.rotational_inertia, ".3g")]
            lines.append(f"| {row.chain} | {COLUMN_LABELS[k]} | " + " | ".join(cells) + " |")
    lines += ["", _footnote(c), ""]
    return "\n".join(lines)


def _chain_mass_header(column: str) -> str:
    """The chain-mass table's header of ``column``, with its unit."""
    return f"{COLUMN_LABELS[column]} mass [kg]" + (" (± 1 std)" if column == "identified" else "")


def _footnote(c: Comparison) -> str:
    """What the sources mean, with the counts of this table (so the note cannot contradict the table)."""
    kinds: dict[str, list[BodyRow]] = {"data": [], "not identified": [], "from prior": []}
    for b in c.bodies:
        kinds[_short_label(b.mass_source)].append(b)
    parts = [f"{len(kinds['data'])} of {len(c.bodies)} body masses were determined by the data"]
    if kinds["not identified"]:
        parts.append(f"{len(kinds['not identified'])} were free but not identified: "
                     f"{', '.join(b.body for b in kinds['not identified'])} (the data fix only their combinations "
                     "with other parameters, so each value shown depends on the prior and has no std)")
    frozen = kinds["from prior"]
    if frozen:
        as_cad = sum(b.identified_mass == b.cad_mass for b in frozen)
        parts.append(f"{len(frozen)} were not free, so their identified mass is the calibration's prior "
                     + ("(CAD's value)" if as_cad == len(frozen) else
                        f"({as_cad} of them CAD's value, the others an earlier calibration's)"))
    carriers = [b.body for b in c.bodies if _split_source(b.mass_source)[1] is not None]
    if carriers:
        parts.append(f"the payload is merged into {', '.join(carriers)}")
    ref = _body_reference(c)
    return ("Notes: " + "; ".join(parts) + ". The ± values are one standard deviation from the residual noise, "
            "given only for masses the data determined. Errors are (value − reference) / |reference| for masses "
            f"(reference: {COLUMN_LABELS[ref]}), ‖value − reference‖ / ‖reference‖ for first moments and "
            "rotational inertias, and ‖Δ CoM‖ in mm for centres of mass; n/a marks a value that is missing or "
            "a reference of 0.")


def _summary(c: Comparison) -> str:
    """One paragraph: the largest errors of each column, bodies and chains."""
    ref = _body_reference(c)
    ref_name = COLUMN_LABELS[ref]
    out = [] if ref == "truth" else ["No truth was given: the errors below are deviations from CAD."]

    def worst(items):
        items = [(abs(v), v, name) for v, name in items if v is not None]
        return max(items) if items else None

    for k in ("cad", "identified"):
        if k == ref:
            continue
        w = worst((_pct(_body_value(b, k), _body_value(b, ref)), b.body) for b in c.bodies)
        if w is not None:
            out.append(f"Largest {COLUMN_LABELS[k]} body-mass error vs {ref_name}: {w[1]:+.3g} % ({w[2]}).")
    chain_ref = c.chains[0].error_reference if c.chains else ref
    for k in c.columns:
        if k == chain_ref:
            continue
        w = worst((_pct(r.value(k).mass, r.value(chain_ref).mass) if r.value(k) is not None else None, r.chain)
                  for r in c.chains)
        i = worst((100 * r.errors[k].rotational_inertia if k in r.errors else None, r.chain) for r in c.chains)
        if w is not None:
            text = f"Largest {COLUMN_LABELS[k]} chain-mass error: {w[1]:+.3g} % ({w[2]})"
            text += "." if i is None else f", rotational-inertia error {i[1]:.3g} % ({i[2]})."
            out.append(text)
    n_prior = sum(from_prior(b.mass_source) for b in c.bodies)
    out.append(f"{len(c.bodies) - n_prior} of {len(c.bodies)} body masses were determined by the data; the other "
               f"{n_prior} depend on the prior (not free or not identified).")
    return "**Summary.** " + " ".join(out)


@dataclass(frozen=True)
class Series:
    """One column of one panel: per label the error (None = missing), its std (None = none) and whether the
    value came from the prior. ``values`` / ``stds`` in the panel's unit."""

    column: str
    values: tuple
    stds: tuple
    prior: tuple


def panels(c: Comparison) -> dict:
    """The data the charts draw: ``{"bodies": [...], "chains": [...]}``, each a list of
    ``(title, y label, labels, [Series, ...])`` panels (errors in % or mm, against the truth or CAD)."""
    ref = _body_reference(c)
    ref_name = COLUMN_LABELS[ref]
    body_cols = [k for k in ("cad", "identified") if k != ref]
    names = [b.body for b in c.bodies]

    def body_series(k, value, std, source):
        return Series(k, tuple(value(b) for b in c.bodies),
                      tuple(std(b) if k == "identified" else None for b in c.bodies),
                      tuple(k == "identified" and from_prior(source(b)) for b in c.bodies))

    bodies = [
        ("body mass", f"mass error vs {ref_name} [%]", names,
         [body_series(k, lambda b, k=k: _pct(_body_value(b, k), _body_value(b, ref)),
                      lambda b: None if b.identified_mass_std is None or not _body_value(b, ref)
                      else 100 * b.identified_mass_std / abs(_body_value(b, ref)),
                      lambda b: b.mass_source) for k in body_cols]),
        ("body centre of mass", f"‖CoM − CoM {ref_name}‖ [mm]", names,
         [body_series(k, lambda b, k=k: _com_error_mm(_body_com(b, k), _body_com(b, ref)), lambda b: None,
                      lambda b: b.com_source) for k in body_cols])]
    chain_ref = c.chains[0].error_reference if c.chains else ref
    chain_cols = [k for k in c.columns if k != chain_ref]
    labels = [r.chain for r in c.chains]

    def chain_series(k, value, std, prior):
        return Series(k, tuple(value(r) for r in c.chains),
                      tuple(std(r) if k == "identified" else None for r in c.chains),
                      tuple(k == "identified" and prior(r) for r in c.chains))

    def rel(field):
        return lambda r, k: None if k not in r.errors else 100 * getattr(r.errors[k], field)

    mass_std = (lambda r: None if r.mass_std is None or not r.value(chain_ref).mass
                else 100 * r.mass_std / abs(r.value(chain_ref).mass))
    frozen = lambda r: _split_source(r.mass_source) == ("frozen (prior)", None)  # noqa: E731  every value prior
    chain_ref_name = COLUMN_LABELS[chain_ref]
    chains = [
        ("chain mass", f"mass error vs {chain_ref_name} [%]", labels,
         [chain_series(k, lambda r, k=k: None if r.value(k) is None else _pct(r.value(k).mass, r.value(chain_ref).mass),
                       mass_std, lambda r: from_prior(r.mass_source)) for k in chain_cols]),
        ("chain first moment (base frame, q_ref)", f"first-moment error vs {chain_ref_name} [%]", labels,
         [chain_series(k, lambda r, k=k: rel("first_moment")(r, k), lambda r: None, frozen) for k in chain_cols]),
        ("chain rotational inertia (base frame, q_ref)", f"rot. inertia error vs {chain_ref_name} [%]", labels,
         [chain_series(k, lambda r, k=k: rel("rotational_inertia")(r, k), lambda r: None, frozen)
          for k in chain_cols])]
    return {"bodies": bodies, "chains": chains}


def _draw_panel(ax, title: str, ylabel: str, labels, series) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    n = len(labels)
    width = 0.8 / max(len(series), 1)
    x = np.arange(n, dtype=float)
    handles, extra = [], {}
    for i, s in enumerate(series):
        pos = x - 0.4 + width * (i + 0.5)
        colour = _COLOURS[s.column]
        ok = [j for j, v in enumerate(s.values) if v is not None and np.isfinite(v)]
        bars = ax.bar(pos[ok], [s.values[j] for j in ok], width, color=colour, edgecolor=colour, linewidth=0.8)
        handles.append(Patch(facecolor=colour, label=COLUMN_LABELS[s.column]))
        for j, bar in zip(ok, bars):
            if s.prior[j]:
                bar.set_facecolor("lightgrey")
                bar.set_hatch("///")
                extra["prior"] = Patch(facecolor="lightgrey", edgecolor="grey", hatch="///",
                                       label="value from the prior (not identified / not free)")
        err = [j for j in ok if s.stds[j] is not None and np.isfinite(s.stds[j])]
        if err:
            ax.errorbar(pos[err], [s.values[j] for j in err], yerr=[s.stds[j] for j in err], fmt="none",
                        ecolor="black", elinewidth=1.0, capsize=3)
            extra["std"] = Line2D([], [], color="black", marker="|", markersize=8, linestyle="none",
                                  label="± 1 std (identified)")
        missing = [j for j in range(n) if j not in ok]
        if missing:
            ax.plot(pos[missing], np.zeros(len(missing)), linestyle="none", marker="x", color=colour, markersize=6)
            for j in missing:
                ax.annotate("n/a", (pos[j], 0.0), textcoords="offset points", xytext=(0, 5), ha="center",
                            va="bottom", rotation=90, fontsize=7, color=colour)
            extra["n/a"] = Line2D([], [], color="grey", marker="x", linestyle="none", label="n/a: no value")
    ax.axhline(0.0, color="black", linewidth=0.6)
    nonzero = [abs(v) for s in series for v in s.values if v is not None and np.isfinite(v) and v != 0]
    if nonzero and "[%]" in ylabel and max(nonzero) > 20.0 and max(nonzero) > 50 * min(nonzero):
        # keep small identified errors visible beside large CAD errors: linear only below the smallest one
        linthresh = float(np.clip(10.0 ** np.floor(np.log10(min(nonzero))), 1e-3, 1.0))
        ax.set_yscale("symlog", linthresh=linthresh)
        ylabel += " (symlog)"
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=45, ha="right", fontsize=8)
    ax.set_xlim(-0.6, n - 0.4)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", linewidth=0.3)
    ax.legend(handles=handles + list(extra.values()), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              borderaxespad=0.0)


def figures(c: Comparison) -> dict:
    """The report's charts as matplotlib figures (Agg): ``{"bodies": Figure, "chains": Figure}``.

    One panel per quantity (body mass, body CoM; chain mass, first moment, rotational inertia): the error of
    each column against the truth (or CAD without truth) in % (CoM: distance in mm), the identified std as
    error bars where the calibration gives one, values from the prior hatched grey, missing values an "n/a"
    marker (never a bar). The caller closes the figures.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = {}
    for name, group in panels(c).items():
        n = max(len(group[0][2]), 1) if group else 1
        fig, axes = plt.subplots(len(group), 1, figsize=(max(6.0, 0.5 * n + 2.0) + 2.6, 2.8 * len(group) + 0.6),
                                 squeeze=False)
        for ax, (title, ylabel, labels, series) in zip(axes[:, 0], group):
            _draw_panel(ax, f"{c.robot}: {title}", ylabel, labels, series)
        fig.tight_layout()
        out[name] = fig
    return out


def _plots(c: Comparison, out: Path) -> None:
    import matplotlib.pyplot as plt

    from hybrid_felan.io import atomic_file

    figs = figures(c)
    try:
        for name, fig in figs.items():
            with atomic_file(out / f"{name}.png", "wb") as fh:
                fig.savefig(fh, format="png", dpi=100)
    finally:
        for fig in figs.values():
            plt.close(fig)
