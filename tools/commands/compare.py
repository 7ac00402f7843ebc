"""``hybrid-felan compare``: CAD vs identified vs truth vs learned inertial parameters, per body and per chain."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "Compare CAD, identified, true and learned inertial parameters (Markdown + JSON + PNG report)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, help="catalogue name or URDF path")
    parser.add_argument("--floating-base", action="store_true", help="with a URDF path: add a free flyer")
    parser.add_argument("--calibration", required=True, help="result JSON of hybrid-felan calibrate")
    parser.add_argument("--true", dest="truth", default=None,
                        help='the truth: a simulated data set (.npz, its true robot is rebuilt), a JSON '
                             '{"parameters": (n_bodies, 10)} or a JSON true-robot spec; without it errors are '
                             'against CAD')
    parser.add_argument("--model", default=None,
                        help="learned model FAMILY:DIR or DIR (a saved model, or the output folder of train)")
    parser.add_argument("--out", required=True, help="output folder (a new or empty one, or any with --force)")
    parser.add_argument("--force", action="store_true",
                        help="write into an existing output folder, replacing the files this command writes")


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.calibration import CalibrationResult, compare, load_learned_model, load_truth
    from hybrid_felan.calibration.report import source_label
    from hybrid_felan.io import check_output, staged_folder
    from hybrid_felan.tools.commands.evaluate import model_files
    from hybrid_felan.tools.commands.info import load_robot

    out = check_output(args.out, force=args.force, folder=True, what="output folder",
                       inputs=(args.calibration, args.truth, args.robot if Path(args.robot).is_file() else None,
                               *([] if args.model is None else model_files(_model_dir(args.model)))))
    robot = load_robot(args.robot, args.floating_base)
    result = CalibrationResult.load(args.calibration, robot=robot)
    truth = load_truth(args.truth, robot) if args.truth else None
    learned = load_learned_model(args.model, robot) if args.model else None
    report = compare(robot, result, truth=truth, learned=learned)
    with staged_folder(out) as staged:  # the four files or none
        report.write(staged)
    ref = report.chains[0].error_reference if report.chains else "cad"
    print(f"chain masses [kg], errors vs {ref} [%]:")
    for row in report.chains:
        parts = [f"{row.chain:<6}"]
        for k in report.columns:
            v = row.value(k)
            if v is None:
                parts.append(f"{k} n/a")
                continue
            text = f"{k} {v.mass:.4f}"
            if k == "identified" and row.mass_std is not None:
                text += f" ± {row.mass_std:.2g}"
            if k != ref and row.value(ref).mass:
                text += f" ({100 * (v.mass - row.value(ref).mass) / abs(row.value(ref).mass):+.3g} %)"
            parts.append(text)
        print("  ".join(parts) + f"  [{source_label(row.mass_source)}]")
    print(f"wrote {args.out}/comparison.md, comparison.json, bodies.png, chains.png")
    return 0


def _model_dir(spec: str) -> Path:
    """The folder of ``--model FAMILY:DIR`` or ``--model DIR`` (the rule of ``load_learned_model``)."""
    family, sep, rest = spec.partition(":")
    return Path(rest) if sep and family and "/" not in family and not Path(spec).exists() else Path(spec)
