"""``hybrid-felan calibrate``: physically consistent identification of a payload / chain / bodies from a data set."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import ConfigError

HELP = "Identify a payload, a chain or bodies from a data set; write the result JSON and a calibrated URDF."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, help="catalogue name or URDF path")
    parser.add_argument("--floating-base", action="store_true", help="with a URDF path: add a free flyer")
    parser.add_argument("--data", required=True, help="TrajectoryDataset .npz")
    parser.add_argument("--free", required=True, action="append",
                        help="payload | chain:NAME[,NAME] | bodies:JOINT[,JOINT] | all | friction (repeatable)")
    parser.add_argument("--payload-frame", default=None, help="frame of the payload (default the end effector)")
    parser.add_argument("--payload-box", type=float, default=0.25, help="half side (m) of the payload's box")
    parser.add_argument("--prior", default=None, help="an earlier calibration result JSON (frozen values, ridge target)")
    parser.add_argument("--no-friction", action="store_true", help="do not identify friction and offsets")
    parser.add_argument("--method", default="lmi", choices=["lmi", "log_cholesky"], help="PSD constraint method")
    parser.add_argument("--regularization", type=float, default=1e-6, help="ridge towards the prior (relative)")
    parser.add_argument("--total-mass", type=float, default=None, help="known total mass, kg")
    parser.add_argument("--weights", default="ones", choices=["ones", "auto"], help="row weights")
    parser.add_argument("--no-boxes", action="store_true", help="no collision-geometry boxes")
    parser.add_argument("--out", required=True, help="output folder")


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.calibration import Box, CalibrationResult, SolverSettings, identify, parse_free, write_calibrated_urdf
    from hybrid_felan.tools.commands.info import load_robot

    robot = load_robot(args.robot, args.floating_base)
    data = TrajectoryDataset.load(args.data)
    data.check_robot(robot)
    free = parse_free(robot, args.free, payload_frame=args.payload_frame, friction=not args.no_friction,
                      offsets=not args.no_friction)
    prior = CalibrationResult.load(args.prior) if args.prior else None
    if args.payload_box <= 0:
        raise ConfigError("--payload-box must be positive")
    h = args.payload_box
    result = identify(
        robot, data, free, prior=prior, weights="auto" if args.weights == "auto" else None,
        boxes=None if args.no_boxes else "collision", payload_box=Box((-h, -h, -h), (h, h, h)),
        total_mass=args.total_mass, settings=SolverSettings(method=args.method, regularization=args.regularization),
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result_path = result.save(out / "calibration.json")
    urdf = write_calibrated_urdf(result, robot, out / f"{robot.name}_calibrated.urdf")
    (out / "urdf_report.json").write_text(json.dumps(dict(urdf), indent=1))
    cert = result.certificate
    print(f"{robot.name}: {len(result.free_indices)} free parameters, rank {result.identifiability['rank']}, "
          f"{result.n_samples} samples")
    print(f"  certificate: consistent={cert.consistent} min eig {cert.min_eigenvalue:.3g} max residual "
          f"{cert.max_residual:.3g} ({cert.status}, {cert.qp_iterations} QP iterations)")
    if not result.cad_consistency["consistent"]:
        print(f"  CAD inconsistent bodies: {', '.join(result.cad_consistency['inconsistent_bodies'])}")
    if result.payload is not None:
        p = result.to_dict()["payload"]
        print(f"  payload on {p['frame']}: mass {p['mass']:.4f} kg, CoM {np.round(p['com'], 4).tolist()} m")
    unid = [q["name"] for q in result.identifiability["quantities"] if not q["identified"]]
    if unid:
        print(f"  not identified (prior values): {', '.join(unid)}")
    print(f"  fit RMSE per dof: {np.array2string(result.fit_rmse, precision=4)}")
    print(f"  wrote {result_path} and {urdf['path']}")
    return 0
