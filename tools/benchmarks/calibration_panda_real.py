"""Real Panda (Gaz et al. 2019): nMSE per joint of CAD, CAD + friction, and the consistent identification.

Train on the first part of the excitation log, test on the later part (``split_by_time``). Accelerations:
``hybrid_felan.data.loaders.load_panda_gaz2019`` (uniform resampling, zero-phase Butterworth on the velocity,
central differences). nMSE_j = MSE_j / Var(τ_j) on the test part. The identified models bound each link's
mass to ``--mass-bounds`` times CAD's (default ``DEFAULT_MASS_BOUNDS``); one LMI run without mass bounds is
kept beside them, and every identified model's masses are reported beside CAD's (ratio, links at a bound).
The same run from the command line (after saving the training part as a data set)::

    hybrid-felan calibrate --robot panda --data train.npz --free all --weights auto --prior-weight 1e-4 \
        --box-margin 0.02 --mass-bounds 0.5 2.0 --out OUT

Usage: ``python tools/benchmarks/calibration_panda_real.py [--quick] [--folder PATH] [--mass-bounds LO HI]``.
"""

from __future__ import annotations

import argparse
import os
import sys

# one BLAS thread: on this shared 2-core machine multi-threaded BLAS was ~5x slower under load
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
import time
from pathlib import Path

import numpy as np


from hybrid_felan.tools.benchmarks._common import machine_notes, save_results  # noqa: E402
from hybrid_felan.calibration import SolverSettings, collision_boxes, identify, parse_free  # noqa: E402
from hybrid_felan.calibration.identification import DEFAULT_MASS_BOUNDS  # noqa: E402
from hybrid_felan.data.loaders import load_panda_gaz2019  # noqa: E402
from hybrid_felan.robots import RobotModel  # noqa: E402

DEFAULT_FOLDER = Path(__file__).resolve().parents[3] / "shared" / "data" / "panda_gaz2019"


def nmse(pred, tau):
    return np.mean((pred - tau) ** 2, axis=0) / np.var(tau, axis=0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--output", type=Path, default=None,
                        help="results JSON (default tools/benchmarks/results/calibration_panda_real[_quick].json)")
    parser.add_argument("--folder", default=str(DEFAULT_FOLDER))
    parser.add_argument("--train-fraction", type=float, default=0.6)
    parser.add_argument("--mass-bounds", type=float, nargs=2, default=list(DEFAULT_MASS_BOUNDS), metavar=("LO", "HI"),
                        help="link masses within LO..HI times CAD's")
    parser.add_argument("--box-margin", type=float, default=0.02, help="collision boxes grown by this, m")
    parser.add_argument("--prior-weight", type=float, default=1e-4, help="ridge towards CAD (SolverSettings.regularization)")
    args = parser.parse_args(argv)
    bounds = tuple(args.mass_bounds)
    folder = Path(args.folder)
    if not folder.is_dir():
        print(f"data folder {folder} not found: nothing to do")
        return 0
    t0 = time.perf_counter()
    panda = RobotModel.from_name("panda")
    data = load_panda_gaz2019(folder)
    step = 20 if args.quick else 5
    data = data.select(np.arange(0, len(data), step))
    train, test = data.split_by_time(args.train_fraction)
    boxes = collision_boxes(panda, margin=args.box_margin)
    models = {"cad": None}
    fr = identify(panda, train, parse_free(panda, "friction"), boxes=boxes)
    models["cad+friction"] = fr
    results = {}
    for method, mb in (("lmi", None), ("lmi", bounds), ("log_cholesky", bounds)):
        name = f"identified ({method})" if mb is not None else f"identified ({method}, no mass bounds)"
        models[name] = identify(panda, train, parse_free(panda, "all"), boxes=boxes, weights="auto", mass_bounds=mb,
                                settings=SolverSettings(method=method, regularization=args.prior_weight))
    for name, res in models.items():
        pred = panda.rnea(test.q, test.v, test.a) if res is None else res.predict(panda, test.q, test.v, test.a)
        e = nmse(pred, test.tau)
        row = {"nmse_per_joint": e.tolist(), "nmse_mean": float(e.mean())}
        if res is not None:
            row.update(consistent=res.certificate.consistent, certified=res.certificate.certified,
                       status=res.certificate.status, time_s=res.timings["total"], rank=res.identifiability.rank,
                       n_free=int(res.free_indices.size))
            if res.free.bodies:
                table = res.mass_table()
                row["masses"] = {
                    "bounds": table["bounds"],
                    "bodies": {b["body"]: {"mass_kg": b["mass"], "cad_mass_kg": b["cad_mass"], "ratio": b["ratio"],
                                           "at_bound": b["at_bound"]} for b in table["bodies"]},
                    "total_kg": table["total"]["mass"], "cad_total_kg": table["total"]["cad_mass"],
                    "total_ratio": table["total"]["ratio"],
                    "max_ratio_factor": max(max(b["ratio"], 1.0 / b["ratio"]) for b in table["bodies"]),
                    "at_bound": list(res.bodies_at_bound),
                }
        results[name] = row
    cad_report = models["cad+friction"].cad_consistency.to_dict()
    print(f"real Panda: train {len(train)} / test {len(test)} samples (every {step}th of 1 kHz), "
          f"CAD inconsistent bodies: {', '.join(cad_report['inconsistent_bodies'])}")
    print(f"  {'model':<38} " + " ".join(f"{'j' + str(k + 1):>7}" for k in range(7)) + f" {'mean':>7}  consistent")
    for name, r in results.items():
        print(f"  {name:<38} " + " ".join(f"{v:>7.4f}" for v in r["nmse_per_joint"]) + f" {r['nmse_mean']:>7.4f}  "
              f"{r.get('consistent', '—')}")
    for name, r in results.items():
        if "masses" in r:
            m = r["masses"]
            print(f"  {name}: mass / CAD " + " ".join(f"{b['ratio']:.2f}" for b in m["bodies"].values())
                  + f"; total {m['total_kg']:.2f} kg / CAD {m['cad_total_kg']:.2f} kg ({m['total_ratio']:.3f})"
                  + (f"; at bound: {', '.join(m['at_bound'])}" if m["at_bound"] else ""))
    out = {"config": {"quick": args.quick, "train_fraction": args.train_fraction, "step": step,
                      "box_margin_m": args.box_margin, "regularization": args.prior_weight, "weights": "auto",
                      "mass_bounds": list(bounds),
                      "metric": "nMSE_j = MSE_j / Var(tau_j) on the test part (split_by_time, later part), mean over j"},
           "machine": machine_notes(), "robot": "panda", "train_samples": len(train), "test_samples": len(test),
           "cad_consistency": cad_report, "results": results, "wall_time_s": time.perf_counter() - t0}
    save_results("calibration_panda_real", out, quick=args.quick, output=args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
