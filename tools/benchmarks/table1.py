"""Table I of the first seed (modular FeLaN), reproduced in simulation with b1 / b1_z1 in MuJoCo contact.

Stand-ins for the seed's "Spot" and "Spot with arm": two true robots made from the CAD models ``b1`` and
``b1_z1`` (perturbed links, joint friction, armature). They are two units of one design, as the seed's two
Spots are: the same design error on the bodies they share (legs, trunk; ±15 % mass, ±1 cm CoM, ±10 %
inertia, drawn per body name from one ``design_seed``), then a unit error of their own (±2 %, ±2 mm, ±2 %)
and their own friction and armature; the arm exists only on ``b1_z1``. They stand on the floor in MuJoCo under PD control with
joint excitation and base pushes (``hybrid_felan.sim.contact.simulate_contact``).

Data: 24k training samples per robot (24 trajectories × 1k, 10 s at 100 Hz), 6k test samples per robot
(6 trajectories); the robot-specific FeLaN models train on their robot's 24k, the modular models on the
combined 12k + 12k (the first 12 training trajectories of each robot). A simulation in which the robot
falls is re-run with the next seed (recorded). Validation (early stopping, restored weights) uses
whole held-out training trajectories, never the test set. Every network is 2 layers × 16 neurons.

Rows: FeLaN b1, FeLaN b1_z1, modular FeLaN ``w_m = 0``, modular FeLaN ``w_m = 1e-3``, the hybrid (when
``hybrid_felan.models.hybrid`` is available), and the CAD model for reference. Columns: test nMSE per robot
(mean over the actuated joints of ``mean((τ − τ̂)²)/var(τ)``, in %, of the generalised-force target
``Sᵀτ + push + Σ J_cᵀ[f_c; m_c]``), ``|Δm|`` total / base / arm / legs (kg, against the true robot; per
robot ``b1 | b1_z1`` for models of both), parameter count.

The script also reports which chain masses the data can identify: a chain's mass ``Σ_{i∈k} m_i`` is
identifiable from the recorded generalised forces when its indicator is orthogonal to the null space of the
stacked inertial-parameter regressor of the true robot on the training states.

Run: ``python tools/benchmarks/table1.py [--quick] [--data-dir DIR] [--budget SECONDS]``; writes
``tools/benchmarks/results/table1.json`` and ``tools/benchmarks/results/table1.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch

from hybrid_felan.tools.benchmarks._common import machine_notes  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS_JSON = HERE / "results" / "table1.json"
RESULTS_MD = HERE / "results" / "table1.md"

ROBOTS = ("b1", "b1_z1")
TRUE_ROBOTS = {  # make_true_robot arguments: two units of one design (shared design error, own unit error)
    "b1": {"seed": 101, "design_seed": 7, "bounds": {"mass": 0.15, "com": 0.01, "inertia": 0.1},
           "unit_bounds": {"mass": 0.02, "com": 0.002, "inertia": 0.02}, "armature": 0.01,
           "coulomb": 0.3, "viscous": 0.05},
    "b1_z1": {"seed": 202, "design_seed": 7, "bounds": {"mass": 0.15, "com": 0.01, "inertia": 0.1},
              "unit_bounds": {"mass": 0.02, "com": 0.002, "inertia": 0.02}, "armature": 0.015,
              "coulomb": 0.4, "viscous": 0.08},
}
FULL = {"trajectory_duration": 10.0, "decimation": 10, "n_train_traj": 24, "n_test_traj": 6, "n_modular_traj": 12,
        "epochs": 300, "batch_size": 512, "lr": 3e-3, "lr_schedule": "cosine", "lr_min_ratio": 0.02,
        "patience": 40, "val_fraction": 0.17, "width": 16, "depth": 2, "identifiability_samples": 1500}
QUICK = dict(FULL, trajectory_duration=1.0, n_train_traj=2, n_test_traj=1, n_modular_traj=1, epochs=2,
             patience=None, val_fraction=0.34, identifiability_samples=100)


# ---------------------------------------------------------------------------------------------- robots, data
def true_robots() -> dict:
    from hybrid_felan.robots import RobotModel
    from hybrid_felan.sim.true_robot import PerturbationBounds, make_true_robot

    out = {}
    for name in ROBOTS:
        spec = TRUE_ROBOTS[name]
        out[name] = make_true_robot(RobotModel.from_name(name), seed=spec["seed"], design_seed=spec["design_seed"],
                                    bounds=PerturbationBounds(**spec["bounds"]),
                                    unit_bounds=PerturbationBounds(**spec["unit_bounds"]), armature=spec["armature"],
                                    coulomb=spec["coulomb"], viscous=spec["viscous"])
    return out


SKIPPED: list = []  # simulations that diverged (recorded in the results)


def simulate(trues: dict, cfg: dict, data_dir: Path, seed: int, progress: bool) -> dict:
    """{robot: (train, test)} TrajectoryDatasets, cached as .npz in ``data_dir`` (keyed by the settings)."""
    from hybrid_felan.data import TrajectoryDataset, concatenate
    from hybrid_felan.errors import SimulationError
    from hybrid_felan.sim.contact import ContactSimConfig, simulate_contact

    data_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    n_traj = cfg["n_train_traj"] + cfg["n_test_traj"]
    for r_index, name in enumerate(ROBOTS):
        parts = []
        for k in range(n_traj):
            for attempt in range(5):  # a robot that falls (base below the floor) is re-run with another seed
                sim_seed = seed * 100_000 + 10_000 * r_index + 100 * attempt + k
                sim_cfg = ContactSimConfig(duration=cfg["trajectory_duration"], decimation=cfg["decimation"],
                                           seed=sim_seed)
                tag = (f"{name}_seed{TRUE_ROBOTS[name]['seed']}_design{TRUE_ROBOTS[name]['design_seed']}_sim{sim_seed}_{cfg['trajectory_duration']:g}s"
                       f"_dec{cfg['decimation']}")
                path = data_dir / f"{tag}.npz"
                failed = data_dir / f"{tag}.diverged.txt"  # a cached failure: go straight to the next seed
                if path.exists():
                    ds = TrajectoryDataset.load(path)
                    break
                if failed.exists():
                    SKIPPED.append({"robot": name, "sim_seed": sim_seed, "error": failed.read_text()})
                    continue
                try:
                    ds = simulate_contact(trues[name], sim_cfg, progress=progress)
                except SimulationError as err:
                    print(f"  {name} trajectory {k}: {err}; another seed", flush=True)
                    SKIPPED.append({"robot": name, "sim_seed": sim_seed, "error": str(err)})
                    failed.write_text(str(err))
                    continue
                ds.save(path)
                break
            else:
                raise SimulationError(f"{name}: five simulations of trajectory {k} diverged")
            parts.append(dataclasses.replace(ds, trajectory=np.full(len(ds), k)))
        train = concatenate(parts[:cfg["n_train_traj"]])
        test = concatenate(parts[cfg["n_train_traj"]:])
        out[name] = (train, test)
        print(f"  {name}: {len(train)} training, {len(test)} test samples", flush=True)
    return out


def first_trajectories(ds, k: int):
    return ds.select(np.isin(ds.trajectory, np.unique(ds.trajectory)[:k]))


# ---------------------------------------------------------------------------------------------- identifiability
def chain_mass_identifiability(true, data, n_samples: int, seed: int) -> dict:
    """Which chain masses the data identify: the chain-mass indicator against the regressor's null space.

    The regressor ``Y(q, v, a)`` of the true robot (inertial parameters, friction excluded) maps the body
    parameters to the generalised forces; a linear function ``cᵀπ`` is identifiable iff ``c`` has no
    component in ``null(Y)``. Returns the relative null-space component of each chain mass (0: identified).
    """
    robot = true.robot
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(data), size=min(n_samples, len(data)), replace=False))
    Y = robot.regressor(data.q[idx], data.v[idx], data.a[idx]).reshape(-1, 10 * robot.n_bodies)
    scale = np.linalg.norm(Y, axis=0)
    scale[scale == 0] = 1.0
    # vt must span R^p: full only when there are fewer rows than parameters (never the (rows, rows) U otherwise)
    _, s, vt = np.linalg.svd(Y / scale, full_matrices=Y.shape[0] < Y.shape[1])
    rank = int((s > s[0] * 1e-9).sum())
    null = vt[rank:].T  # null space in scaled coordinates
    out = {"regressor_rank": rank, "n_parameters": 10 * robot.n_bodies}

    def component(c):
        c = c / scale  # in the scaled coordinates z = π·scale (Y/scale · z = Yπ): cᵀπ = (c/scale)ᵀz
        return float(np.linalg.norm(null.T @ c) / np.linalg.norm(c)) if null.size else 0.0

    groups = {c.name: list(c.body_indices) for c in robot.all_chains}
    groups["total"] = list(range(robot.n_bodies))
    for name, bodies in groups.items():
        c = np.zeros(10 * robot.n_bodies)
        c[np.array(bodies) * 10] = 1.0
        out[name] = component(c)
    return out


# ---------------------------------------------------------------------------------------------- models
def training_config(cfg: dict, seed: int, budget: float | None, progress: bool):
    from hybrid_felan.models.training import TrainingConfig

    return TrainingConfig(epochs=cfg["epochs"], batch_size=cfg["batch_size"], lr=cfg["lr"],
                          lr_schedule=cfg["lr_schedule"], lr_min=cfg["lr"] * cfg["lr_min_ratio"],
                          patience=cfg["patience"], val_fraction=cfg["val_fraction"], seed=seed,
                          max_seconds=budget, progress=progress)


def build_models(trues: dict, cfg: dict, seed: int, budget: float | None, progress: bool) -> dict:
    """Row name -> (model factory, training data selector). Factories are called lazily."""
    from hybrid_felan.models.felan import FeLaN, FeLaNSettings, ModularFeLaN, ModularFeLaNSettings

    cads = {k: t.cad for k, t in trues.items()}
    tc = training_config(cfg, seed, budget, progress)
    net = {"width": cfg["width"], "depth": cfg["depth"], "seed": seed}
    combined_mass = float(np.mean([c.total_mass for c in cads.values()]))
    both = (cads["b1"], cads["b1_z1"])

    def felan(name):
        return lambda: FeLaN(cads[name], FeLaNSettings(total_mass_guess=cads[name].total_mass, **net), training=tc)

    def modular(**settings):
        return lambda: ModularFeLaN(both, ModularFeLaNSettings(total_mass_guess=combined_mass, **net, **settings),
                                    training=tc)

    rows = {
        "FeLaN b1": (felan("b1"), "b1"),
        "FeLaN b1_z1": (felan("b1_z1"), "b1_z1"),
        "Modular FeLaN (w_m = 0)": (modular(w_m=0.0), "combined"),
        "Modular FeLaN (w_m = 1e-3)": (modular(w_m=1e-3), "combined"),
        "Modular FeLaN (w_m = 0, CAD mass init)": (modular(w_m=0.0, mass_init="cad"), "combined"),
    }
    for name, share in (("Hybrid (CAD prior + modular FeLaN residual + QP)", True),
                        ("Hybrid, per-robot body corrections", False)):
        hybrid = _hybrid_factory(cads, net, tc, share)
        if hybrid is not None:
            rows[name] = (hybrid, "combined")
    return rows


def _hybrid_factory(cads: dict, net: dict, training, share_bodies: bool):
    """The project's hybrid model on both robots (total mass learned, not given; CoM boxes from the link
    geometry). ``share_bodies``: one correction per shared body for both robots (the design error) or one per
    robot (each unit its own); the residual networks are shared by chain."""
    from hybrid_felan.models.hybrid import HybridModel, HybridSettings

    settings = HybridSettings(total_mass=None, share_bodies=share_bodies, **net)
    return lambda: HybridModel((cads["b1"], cads["b1_z1"]), settings, training=training)


def score(model, tests: dict, trues: dict) -> dict:
    from hybrid_felan.models.metrics import evaluate_model, model_parameter_count

    out = {"parameter_count": model_parameter_count(model), "per_robot": {}}
    for robot in model.robots:
        report = evaluate_model(model, tests[robot.name], true_robot=trues[robot.name])
        out["per_robot"][robot.name] = report.to_dict()
    return out


def cad_score(trues: dict, tests: dict, train_sets: dict) -> dict:
    from hybrid_felan.models import NominalModel
    from hybrid_felan.models.metrics import evaluate_model

    out = {"parameter_count": 0, "per_robot": {}}
    for name, t in trues.items():
        cad = NominalModel(t.cad).fit(train_sets[name])  # nothing to learn: the CAD prior
        out["per_robot"][name] = evaluate_model(cad, tests[name], true_robot=t).to_dict()
    return out


# ---------------------------------------------------------------------------------------------- table
def _cell(values: list, fmt: str) -> str:
    vals = [v for v in values if v is not None and np.isfinite(v)]
    return " \\| ".join(format(v, fmt) for v in vals) if vals else "—"


def table(rows: dict) -> tuple[str, list]:
    header = ["Method", "Test b1 nMSE %", "Test b1_z1 nMSE %", "|Δm| total", "|Δm| base", "|Δm| arm",
              "|Δm| legs", "# parameters", "train samples", "epochs (stop)", "train s"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    records = []
    for name, r in rows.items():
        if "error" in r:
            lines.append(f"| {name} | failed: {r['error'].splitlines()[-1][:80]} |" + " |" * (len(header) - 2))
            continue
        pr = r["per_robot"]

        def nmse(robot):
            return format(100 * pr[robot]["nmse_mean"], ".3g") if robot in pr else "—"

        def mass(key):
            return _cell([None if pr[k]["chain_mass"] is None else pr[k]["chain_mass"][key] for k in ROBOTS if k in pr],
                         ".2f")

        trained = "epochs_run" in r
        cells = [name, nmse("b1"), nmse("b1_z1"), mass("total"), mass("base"), mass("arm"), mass("legs"),
                 str(r["parameter_count"]), str(r.get("n_train", "—")),
                 f"{r['epochs_run']} ({r['stopped_reason']})" if trained else "—",
                 f"{r['wall_time_s']:.0f}" if trained else "—"]
        lines.append("| " + " | ".join(cells) + " |")
        records.append(dict(zip(header, cells)))
    return "\n".join(lines), records


def chain_table(rows: dict) -> str:
    """Per-chain |Δm| (kg) of every model with chain masses, one line per robot and model."""
    chains = ("base", "FL", "FR", "RL", "RR", "arm")
    lines = ["| Method | robot | " + " | ".join(chains) + " |", "|" + "---|" * (len(chains) + 2)]
    for name, r in rows.items():
        for robot, pr in r.get("per_robot", {}).items():
            per = (pr.get("chain_mass") or {}).get("per_chain") or {}
            if "base" not in per:
                continue
            lines.append(f"| {name} | {robot} | " + " | ".join(
                format(per[c], ".3f") if c in per else "—" for c in chains) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small version (< 1 min) for the smoke test")
    parser.add_argument("--data-dir", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "hybrid_felan_table1",
                        help="cache of the simulated data sets (outside the repository)")
    parser.add_argument("--budget", type=float, default=None, help="wall-time budget per model, s")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rows", nargs="*", default=None, help="train only these rows (regular expressions searched in the row names)")
    parser.add_argument("--progress", action="store_true")
    parser.add_argument("--merge", action="store_true",
                        help="keep the rows already in --output that succeeded with the same config (run rows in parts)")
    parser.add_argument("--merge-from", type=Path, nargs="*", default=(),
                        help="also keep the successful rows of these results files (same config and seed)")
    parser.add_argument("--output", type=Path, default=RESULTS_JSON)
    parser.add_argument("--note", type=Path, default=None, help="Markdown appended to the table (provenance)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cfg = QUICK if args.quick else FULL
    t_start = time.perf_counter()
    trues = true_robots()
    print("simulating (MuJoCo contact):", flush=True)
    data = simulate(trues, cfg, args.data_dir, args.seed, args.progress)
    tests = {k: v[1] for k, v in data.items()}
    train_sets = {k: v[0] for k, v in data.items()}
    from hybrid_felan.data import DatasetCollection

    combined = DatasetCollection(tuple(first_trajectories(train_sets[k], cfg["n_modular_traj"]) for k in ROBOTS))
    ident = {k: chain_mass_identifiability(trues[k], train_sets[k], cfg["identifiability_samples"], args.seed)
             for k in ROBOTS}
    for k, v in ident.items():
        named = ", ".join(f"{c} {x:.1e}" for c, x in v.items() if c not in ("regressor_rank", "n_parameters"))
        print(f"  identifiability {k} (null-space component of each chain mass, 0 = identified): {named}")
    rows = {"CAD model (reference)": cad_score(trues, tests, train_sets)}
    previous = {}
    sources = ([args.output] if args.merge and args.output.exists() else []) + list(args.merge_from)
    for source in sources:
        old = json.loads(Path(source).read_text())
        if old.get("config") == cfg and old.get("seed") == args.seed:
            previous.update({k: v for k, v in old["rows"].items() if "error" not in v and k != "CAD model (reference)"})
        else:
            print(f"  {source}: other config or seed, not merged", flush=True)
    for name, (factory, which) in build_models(trues, cfg, args.seed, args.budget, args.progress).items():
        if name in previous and not (args.rows and any(re.search(s, name) for s in args.rows)):
            rows[name] = previous[name]
            print(f"  {name}: kept from {args.output}", flush=True)
            continue
        if args.rows and not any(re.search(s, name) for s in args.rows):
            continue
        fit_data = combined if which == "combined" else train_sets[which]
        print(f"training {name} on {len(fit_data)} samples ...", flush=True)
        t0 = time.perf_counter()
        try:
            model = factory().fit(fit_data)
            r = score(model, tests, trues)
            h = getattr(model, "history_", None)
            r.update(wall_time_s=time.perf_counter() - t0, n_train=len(fit_data), budget_s=args.budget,
                     epochs_run=getattr(h, "epochs_run", None), best_epoch=getattr(h, "best_epoch", None),
                     stopped_reason=getattr(h, "stopped_reason", None), best_val_loss=getattr(h, "best_val_loss", None))
        except Exception:  # noqa: BLE001 - a failing row is reported, the others still run
            r = {"error": traceback.format_exc(), "wall_time_s": time.perf_counter() - t0}
            print(r["error"], flush=True)
        rows[name] = r
        msg = r.get("error", "").splitlines()[-1] if "error" in r else \
            ", ".join(f"{k} nMSE {100 * v['nmse_mean']:.3g} %" for k, v in r["per_robot"].items())
        print(f"  {name}: {msg} ({r['wall_time_s']:.0f} s)", flush=True)
        _write(args, cfg, trues, ident, rows, t_start, partial=True)
    _write(args, cfg, trues, ident, rows, t_start, partial=False)
    return 0


def _write(args, cfg, trues, ident, rows, t_start, *, partial: bool):
    md, records = table(rows)
    out = {"benchmark": "table1", "quick": args.quick, "partial": partial, "seed": args.seed, "config": cfg,
           "budget_per_model_s": args.budget, "true_robots": TRUE_ROBOTS,
           "true_masses": {k: {c.name: float(np.sum(t.robot.inertial_parameters()[list(c.body_indices), 0]))
                               for c in t.robot.all_chains} for k, t in trues.items()},
           "cad_masses": {k: {c.name: float(np.sum(t.cad.inertial_parameters()[list(c.body_indices), 0]))
                              for c in t.cad.all_chains} for k, t in trues.items()},
           "diverged_simulations": SKIPPED, "identifiability": ident, "table": records, "rows": rows,
           "wall_time_s": time.perf_counter() - t_start, "machine": machine_notes(),
           "note": args.note.read_text() if args.note else None}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=2, default=float))
    md_path = args.output.with_suffix(".md")
    ident_lines = [f"- {k}: regressor rank {v['regressor_rank']} of {v['n_parameters']}; null-space component of "
                   + ", ".join(f"{c} {x:.1e}" for c, x in v.items() if c not in ("regressor_rank", "n_parameters"))
                   for k, v in ident.items()]
    md_path.write_text(
        "# Table I (first seed) in simulation: b1 / b1_z1 in MuJoCo contact\n\n"
        + ("*partial: still running*\n\n" if partial else "")
        + md + "\n\n"
        "nMSE: mean over the actuated joints of mean((τ−τ̂)²)/var(τ), in %, on 6k test samples per robot "
        "(the generalised-force target includes the contact forces and moments). |Δm| in kg against the true "
        "robot; `x \\| y` = b1 \\| b1_z1. FeLaN has no per-chain masses (total only).\n\n"
        "Per-chain |Δm| (kg) against the true robot:\n\n" + chain_table(rows) + "\n\n"
        "Identifiability of the chain masses from these data (0 = identified):\n\n" + "\n".join(ident_lines) + "\n\n"
        f"Config: `{json.dumps(cfg)}`, seed {args.seed}; wall-time budget per model: "
        + ", ".join(f"{k} {v.get('budget_s')} s" for k, v in rows.items() if "budget_s" in v) + ".\n"
        + (f"\n{args.note.read_text().strip()}\n" if args.note else ""))
    print(md if not partial else "", flush=True)


if __name__ == "__main__":
    sys.exit(main())
