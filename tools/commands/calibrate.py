"""``hybrid-felan calibrate``: physically consistent identification of a payload / chain / bodies from a data set.

What the data cannot identify is refused, not guessed: every ``--free`` token asks the data for some quantities
(``calibration.identification.requested_quantities``: a payload's mass, CoM and inertia; a chain's mass and
first moment; a body's mass, CoM and inertia; with ``all`` only the base parameters, at least 90 % of those the
used rows can determine, since single link masses of most robots are never identifiable). Of those, the ones
the used rows could determine with some excitation but these data do not make the command exit 2 with one line
naming them and why, writing nothing, unless ``--allow-unidentified`` (then the prior fills them, with a
warning, and ``calibration.json`` lists them under ``unidentified_requested``).

``--prior`` takes an earlier calibration of this robot (its fingerprint checked) or of another robot that shares
bodies with it (a ``b1`` calibration for a ``b1_z1``): the shared bodies (same joint names and places in the
kinematic tree, the floating base's trunk excepted) are transferred, the others stay CAD.
"""

from __future__ import annotations

import argparse
import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.errors import ConfigError
from hybrid_felan.io import atomic_write_text, check_output, staged_folder
from hybrid_felan.robots.source import check_fingerprint

HELP = "Identify a payload, a chain or bodies from a data set; write the result JSON and a calibrated URDF."
DEFAULT_PRIOR_WEIGHT = 1e-6
DEFAULT_MASS_BOUNDS = (0.5, 2.0)  # for --help only; the default is calibration.identification's (a test pins both)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, help="catalogue name or URDF path")
    parser.add_argument("--floating-base", action="store_true", help="with a URDF path: add a free flyer")
    parser.add_argument("--data", required=True, help="TrajectoryDataset .npz")
    parser.add_argument("--free", required=True, action="append",
                        help="payload | chain:NAME[,NAME] | bodies:JOINT|LINK[,...] | all | friction (repeatable)")
    parser.add_argument("--payload-frame", default=None, help="frame of the payload (default the end effector)")
    parser.add_argument("--payload-box", type=float, default=0.25, help="half side (m) of the payload's box")
    parser.add_argument("--prior", default=None,
                        help="an earlier calibration result JSON (frozen values, ridge target): of this robot, or of "
                             "another one sharing bodies (a b1 calibration for b1_z1: the legs are transferred)")
    parser.add_argument("--no-friction", action="store_true", help="do not identify friction and offsets")
    parser.add_argument("--method", default="lmi", choices=["lmi", "log_cholesky"], help="PSD constraint method")
    parser.add_argument("--prior-weight", type=float, default=None,
                        help="weight of the ridge towards the prior (CAD or --prior), relative to each parameter's "
                             f"data weight (AᵀA)_ii: 1 counts the prior as much as the data (default {DEFAULT_PRIOR_WEIGHT:g})")
    parser.add_argument("--regularization", type=float, default=None,
                        help="older name of --prior-weight (the same λ)")
    parser.add_argument("--mass-bounds", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                        help="each freed body's mass within LO..HI times its CAD mass (default "
                             f"{DEFAULT_MASS_BOUNDS[0]:g} {DEFAULT_MASS_BOUNDS[1]:g}); the payload is not bounded")
    parser.add_argument("--no-mass-bounds", action="store_true", help="no mass bounds relative to CAD")
    parser.add_argument("--total-mass", type=float, default=None,
                        help="known total mass (bodies plus payload), kg, e.g. from a datasheet")
    parser.add_argument("--total-mass-tolerance", type=float, default=0.0,
                        help="relative tolerance of --total-mass (0: exact; 0.05: within ±5%%)")
    parser.add_argument("--weights", default="ones", choices=["ones", "auto"], help="row weights")
    parser.add_argument("--no-boxes", action="store_true", help="no collision-geometry boxes")
    parser.add_argument("--box-margin", type=float, default=0.0,
                        help="grow every collision-geometry box by this, m (the real-Panda benchmark uses 0.02)")
    parser.add_argument("--out", required=True, help="output folder (a new or empty one, or any with --force)")
    parser.add_argument("--force", action="store_true",
                        help="write into an existing output folder, replacing the files this command writes")
    parser.add_argument("--allow-unconverged", action="store_true",
                        help="write the result even when the solver did not converge or the result is not consistent "
                             "(it is marked uncertified); by default such a run writes nothing and exits 2")
    parser.add_argument("--allow-unidentified", action="store_true",
                        help="write the result even when the data do not identify what --free asks for (those "
                             "values are the prior's, listed as unidentified); by default such a run writes nothing "
                             "and exits 2")


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.calibration import Box, SolverSettings, identify, parse_free, write_calibrated_urdf
    from hybrid_felan.calibration.identification import requested_quantities
    from hybrid_felan.calibration.solver import IdentificationError
    from hybrid_felan.tools.commands.info import load_robot

    from hybrid_felan.calibration.identification import DEFAULT_MASS_BOUNDS as mass_bounds_default

    prior_weight = _prior_weight(args)
    mass_bounds = None if args.no_mass_bounds else tuple(args.mass_bounds or mass_bounds_default)
    if args.no_mass_bounds and args.mass_bounds is not None:
        raise ConfigError("--mass-bounds and --no-mass-bounds exclude each other")
    if mass_bounds is not None and not (0 <= mass_bounds[0] < mass_bounds[1] and np.isfinite(mass_bounds).all()):
        raise ConfigError(f"--mass-bounds LO HI must satisfy 0 <= LO < HI (fractions of the CAD mass), got "
                          f"{mass_bounds[0]:g} {mass_bounds[1]:g}")
    if not (np.isfinite(args.box_margin) and args.box_margin >= 0):
        raise ConfigError(f"--box-margin must be a length >= 0 in m, got {args.box_margin:g}")
    if args.total_mass is not None and not (np.isfinite(args.total_mass) and args.total_mass > 0):
        raise ConfigError(f"--total-mass must be a positive mass in kg, got {args.total_mass:g}")
    if not (np.isfinite(args.total_mass_tolerance) and 0 <= args.total_mass_tolerance < 1):
        raise ConfigError(f"--total-mass-tolerance must be in [0, 1), got {args.total_mass_tolerance:g}")
    if args.total_mass_tolerance and args.total_mass is None:
        raise ConfigError("--total-mass-tolerance needs --total-mass")
    if args.no_boxes and args.box_margin:
        raise ConfigError("--box-margin and --no-boxes exclude each other")
    out = check_output(args.out, force=args.force, folder=True, what="output folder",
                       inputs=(args.data, args.prior, args.robot if Path(args.robot).is_file() else None))
    robot = load_robot(args.robot, args.floating_base)
    data = TrajectoryDataset.load(args.data)
    data.check_robot(robot)
    check_fingerprint(robot, data.metadata, f"data set {args.data}")
    free = parse_free(robot, args.free, payload_frame=args.payload_frame, friction=not args.no_friction,
                      offsets=not args.no_friction)
    requested = requested_quantities(robot, args.free, payload_frame=args.payload_frame)
    prior, prior_source = _load_prior(args.prior, robot) if args.prior else (None, "CAD")
    if args.payload_box <= 0:
        raise ConfigError("--payload-box must be positive")
    h = args.payload_box
    result = identify(
        robot, data, free, prior=prior, weights="auto" if args.weights == "auto" else None,
        boxes=None if args.no_boxes else "collision", box_margin=args.box_margin, payload_box=Box((-h, -h, -h), (h, h, h)),
        total_mass=args.total_mass, total_mass_tolerance=args.total_mass_tolerance, mass_bounds=mass_bounds,
        settings=SolverSettings(method=args.method, regularization=prior_weight),
    )
    result = replace(result, prior_source=prior_source, requested=requested)
    cert = result.certificate
    if not cert.certified and not args.allow_unconverged:
        _print_summary(robot, result)
        raise IdentificationError(f"the identification is not certified ({'not converged: ' if not cert.converged else ''}"
                               f"{cert.status}, consistent={cert.consistent}); nothing written to {args.out} "
                               "(--allow-unconverged writes it anyway, marked uncertified)")
    gaps = result.identification_gaps(requested)
    if gaps and not args.allow_unidentified:
        _print_summary(robot, result)
        raise IdentificationError(f"the data do not identify {', '.join(gaps)}: {_why(robot, data, result, gaps)}; "
                                  f"nothing written to {args.out} (--allow-unidentified writes it, the prior standing "
                                  "in for them)")
    if gaps:
        warnings.warn(f"writing a calibration whose data do NOT identify {', '.join(gaps)}; "
                      f"{_why(robot, data, result, gaps)}; their values come from the prior ({prior_source}) and "
                      "the constraints, not from the data", stacklevel=1)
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


def _load_prior(path, robot):
    """The prior of ``--prior`` and its description: the earlier result itself when it is of this robot (its
    fingerprint checked), else the bodies it shares with this robot (:func:`transfer_bodies`) over CAD."""
    from hybrid_felan.calibration import CalibrationResult, transfer_bodies
    from hybrid_felan.calibration.jobs import shared_bodies

    earlier = CalibrationResult.load(path)
    if earlier.robot == robot.name and earlier.layout.body_names == robot.body_names:
        return CalibrationResult.load(path, robot=robot), f"calibration {path}"
    shared = shared_bodies(earlier, robot)
    return (transfer_bodies(earlier, robot, bodies=shared),
            f"{len(shared)} bodies from the calibration of {earlier.robot!r} {path} ({', '.join(shared)}), the others "
            "CAD")


def _why(robot, data, result, gaps) -> str:
    """Why the data fall short: how much the actuated joints move (and the rank reached, unless a gap says it)."""
    act = robot.actuated_v_slice
    span = float(np.ptp(data.v[:, act], axis=0).max()) if data.v.shape[1] > act.start else 0.0
    speed = float(np.abs(data.v[:, act]).max(initial=0.0))
    moves = "the joints barely move" if speed < 1e-3 else "the motion does not excite them"
    rank = "" if any(g.startswith("the base parameters") for g in gaps) else (
        f"rank {result.identifiability.rank} of the {result.structural_rank} base parameters these rows can determine; ")
    return f"{rank}{moves} (fastest joint speed {speed:.3g} rad/s, widest speed range {span:.3g} rad/s)"


def _prior_weight(args) -> float:
    """λ from --prior-weight or its older name --regularization (both given: they must agree)."""
    given = [v for v in (args.prior_weight, args.regularization) if v is not None]
    if len(given) == 2 and given[0] != given[1]:
        raise ConfigError(f"--prior-weight {given[0]:g} and --regularization {given[1]:g} are the same setting: "
                          "give one")
    value = given[0] if given else DEFAULT_PRIOR_WEIGHT
    if not (np.isfinite(value) and value >= 0):
        raise ConfigError(f"--prior-weight must be >= 0, got {value:g}")
    return value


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
    if result.prior_source != "CAD":
        print(f"  prior: {result.prior_source}")
    _print_chains(result)
    if ident.unidentified:
        print(f"  not identified (prior values): {', '.join(ident.unidentified)}")
    _print_masses(result)
    print(f"  fit RMSE per dof: {np.array2string(result.fit_rmse, precision=4)}")


def _print_masses(result) -> None:
    """The freed bodies' masses beside CAD's, their ratio and the bounds; a body at a bound flagged."""
    table = result.mass_table()
    rows = [b for b in table["bodies"] if b["free"]]
    if not rows:
        return
    bounds = table["bounds"]
    print("  masses (kg)" + (f", bounds {bounds[0]:g}..{bounds[1]:g} x CAD" if bounds else ", no bounds relative to CAD")
          + ":")
    width = max(len(b["body"]) for b in rows)
    for b in rows:
        ratio = "   —  " if b["ratio"] is None else f"{b['ratio']:6.3f}"
        note = f"  {b['note']} ({b['at_bound']})" if b["at_bound"] else ""
        print(f"    {b['body']:<{width}}  {b['mass']:9.4f}  CAD {b['cad_mass']:9.4f}  ratio {ratio}{note}")
    t = table["total"]
    ratio = "—" if t["ratio"] is None else f"{t['ratio']:.3f}"
    limits = "" if t["lower"] is None else f"  (known {t['lower']:.4g}..{t['upper']:.4g})"
    note = f"  {t['note']} ({t['at_bound']})" if t["at_bound"] else ""
    print(f"    {'total':<{width}}  {t['mass']:9.4f}  CAD {t['cad_mass']:9.4f}  ratio {ratio}{limits}{note}")


def _print_chains(result) -> None:
    """Per chain of the freed bodies: its mass (the sum) ± 1σ when the data determine it, and plainly which of
    its freed bodies the data do not weigh one by one."""
    chains = result.chain_table()
    if not chains:
        return
    print("  chain masses (kg, bodies only; ± 1 std from the fit's noise):")
    width = max(len(c["chain"]) for c in chains)
    for c in chains:
        if c["mass_identified"]:
            std = "" if c["mass_std"] is None else f" ± {c['mass_std']:.2g}"
            value = f"{c['mass']:9.4f}{std}  identified"
        else:
            value = f"{c['mass']:9.4f}  NOT identified (the prior's sum)"
        print(f"    {c['chain']:<{width}}  {value}  CAD {c['cad_mass']:.4f}")
        alone = c["not_separately_identified"]
        if alone and c["mass_identified"]:
            print(f"    {'':<{width}}  only the sum: {', '.join(alone)} not separately identified")
        elif alone:
            print(f"    {'':<{width}}  not identified: {', '.join(alone)}")
