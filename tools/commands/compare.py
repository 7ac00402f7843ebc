"""``hybrid-felan compare``: CAD vs identified vs truth vs learned inertial parameters, per body and per chain."""

from __future__ import annotations

import argparse

HELP = "Compare CAD, identified, true and learned inertial parameters (Markdown + JSON + PNG report)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, help="catalogue name or URDF path")
    parser.add_argument("--floating-base", action="store_true", help="with a URDF path: add a free flyer")
    parser.add_argument("--calibration", required=True, help="result JSON of hybrid-felan calibrate")
    parser.add_argument("--true", dest="truth", default=None, help='JSON {"parameters": (n_bodies, 10)} of the truth')
    parser.add_argument("--model", default=None, help="learned model FAMILY:PATH (e.g. nominal:params.json)")
    parser.add_argument("--out", required=True, help="output folder")


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.calibration import CalibrationResult, compare, load_learned_model
    from hybrid_felan.calibration.report import load_truth
    from hybrid_felan.tools.commands.info import load_robot

    robot = load_robot(args.robot, args.floating_base)
    result = CalibrationResult.load(args.calibration)
    truth = load_truth(args.truth, robot) if args.truth else None
    learned = load_learned_model(args.model, robot) if args.model else None
    report = compare(robot, result, truth=truth, learned=learned, out=args.out)
    for c in report["chains"]:
        print(f"{c['chain']:<6} CAD {c['cad']['mass']:.4f} kg  identified {c['identified']['mass']:.4f} kg"
              + (f"  truth {c['truth']['mass']:.4f} kg" if "truth" in c else "")
              + (f"  learned {c['learned']['mass']:.4f} kg" if "learned" in c else "") + f"  [{c['mass_source']}]")
    print(f"wrote {args.out}/comparison.md, comparison.json, bodies.png, chains.png")
    return 0
