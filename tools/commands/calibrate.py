"""``hybrid-felan calibrate``: physically consistent identification of a payload / chain / bodies from a data set."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import ConfigError
from hybrid_felan.io import atomic_write_text, check_output, staged_folder
from hybrid_felan.robots.source import check_fingerprint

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
    parser.add_argument("--out", required=True, help="output folder (a new or empty one, or any with --force)")
    parser.add_argument("--force", action="store_true",
                        help="write into an existing output folder, replacing the files this command writes")
    parser.add_argument("--allow-unconverged", action="store_true",
                        help="write the result even when the solver did not converge or the result is not consistent "
                             "(it is marked uncertified); by default such a run writes nothing and exits 2")


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.calibration import Box, CalibrationResult, SolverSettings, identify, parse_free, write_calibrated_urdf
    from hybrid_felan.calibration.solver import IdentificationError
    from hybrid_felan.tools.commands.info import load_robot

    out = check_output(args.out, force=args.force, folder=True, what="output folder",
                       inputs=(args.data, args.prior, args.robot if Path(args.robot).is_file() else None))
    robot = load_robot(args.robot, args.floating_base)
    data = TrajectoryDataset.load(args.data)
    data.check_robot(robot)
    check_fingerprint(robot, data.metadata, f"data set {args.data}")
    free = parse_free(robot, args.free, payload_frame=args.payload_frame, friction=not args.no_friction,
                      offsets=not args.no_friction)
    prior = CalibrationResult.load(args.prior, robot=robot) if args.prior else None
    if args.payload_box <= 0:
        raise ConfigError("--payload-box must be positive")
    h = args.payload_box
    result = identify(
        robot, data, free, prior=prior, weights="auto" if args.weights == "auto" else None,
        boxes=None if args.no_boxes else "collision", payload_box=Box((-h, -h, -h), (h, h, h)),
        total_mass=args.total_mass, settings=SolverSettings(method=args.method, regularization=args.regularization),
    )
    cert = result.certificate
    if not cert.certified and not args.allow_unconverged:
        _print_summary(robot, result)
        raise IdentificationError(f"the identification is not certified ({'not converged: ' if not cert.converged else ''}"
                               f"{cert.status}, consistent={cert.consistent}); nothing written to {args.out} "
                               "(--allow-unconverged writes it anyway, marked uncertified)")
    if not cert.refined:
        warnings.warn(f"the solver's outer loop stopped at its iteration limit ({cert.status}): the result is "
                      "consistent and every QP converged, but its objective may still improve", stacklevel=1)
    if not cert.certified:
        warnings.warn(f"writing an UNCERTIFIED calibration ({cert.status}, consistent={cert.consistent})",
                      stacklevel=1)
    result_path = out / "calibration.json"
    urdf_path = out / f"{robot.name}_calibrated.urdf"
    with staged_folder(out, last=("calibration.json",)) as staged:  # all three files or none
        result.save(staged / result_path.name)
        urdf = dict(write_calibrated_urdf(result, robot, staged / urdf_path.name), path=str(urdf_path))
        atomic_write_text(staged / "urdf_report.json", json.dumps(urdf, indent=1))
    _print_summary(robot, result)
    print(f"  wrote {result_path} and {urdf_path}")
    return 0


def _rows_text(robot, rows) -> str:
    """``rows 18-23 of 24`` or ``all 24 rows``."""
    rows = list(rows)
    if len(rows) == robot.nv:
        return f"all {robot.nv} rows"
    spans, start = [], None
    for k, r in enumerate(rows):
        if start is None:
            start = r
        if k + 1 == len(rows) or rows[k + 1] != r + 1:
            spans.append(f"{start}" if start == r else f"{start}-{r}")
            start = None
    return f"rows {', '.join(spans)} of {robot.nv}"


def _print_summary(robot, result) -> None:
    cert = result.certificate
    ident = result.identifiability
    print(f"{robot.name}: {len(result.free_indices)} free parameters, rank {ident.rank}, {result.n_samples} samples")
    print(f"  generalised force: {_rows_text(robot, result.rows_used)} used; target {result.target_source}")
    print(f"  certificate: certified={cert.certified} converged={cert.converged} consistent={cert.consistent} min eig {cert.min_eigenvalue:.3g} max residual "
          f"{cert.max_residual:.3g} ({cert.status}, {cert.qp_iterations} QP iterations)")
    if not result.cad_consistency.consistent:
        print(f"  CAD inconsistent bodies: {', '.join(result.cad_consistency.inconsistent_bodies)}")
    if result.payload is not None:
        p = result.to_dict()["payload"]
        print(f"  payload on {p['frame']}: mass {p['mass']:.4f} kg, CoM {np.round(p['com'], 4).tolist()} m")
    if ident.unidentified:
        print(f"  not identified (prior values): {', '.join(ident.unidentified)}")
    print(f"  fit RMSE per dof: {np.array2string(result.fit_rmse, precision=4)}")
