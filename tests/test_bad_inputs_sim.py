"""Bad inputs of the simulators and ``hybrid-felan simulate``, and the robot's kinematic fingerprint (issue 10).

Every physically invalid request is a ConfigError naming the field (or, on the command line, the flag) and
exits 2 with nothing written; a robot is recognised by the fingerprint of its kinematic tree, not its name.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from types import SimpleNamespace

import numpy as np
import pytest

from hybrid_felan.conventions import pseudo_inertia
from hybrid_felan.data import TrajectoryDataset, concatenate
from hybrid_felan.errors import ConfigError, RobotModelError
from hybrid_felan.robots import RobotModel
from hybrid_felan.robots.catalog import robot_spec
from hybrid_felan.robots.source import FINGERPRINT_KEY, check_fingerprint
from hybrid_felan.sim.excitation import ExcitationConfig, simulate_excitation
from hybrid_felan.sim.free_floating import FreeFloatingConfig
from hybrid_felan.sim.true_robot import (
    MAX_INERTIA_BOUND, Payload, PerturbationBounds, TrueRobotSpec, perturb_body, check_physically_consistent,
    make_true_robot,
)
from hybrid_felan.tools.cli import main

NAN, INF = float("nan"), float("inf")


# ---------------------------------------------------------------------- true robot
@pytest.mark.parametrize("field, value", [
    ("mass", 1.0), ("mass", 5.0), ("mass", -0.1), ("mass", NAN), ("mass", INF),
    ("inertia", 1.0 / 3.0), ("inertia", 0.5), ("inertia", NAN), ("com", NAN), ("com", -0.01), ("mass", "0.1"),
])
def test_perturbation_bounds_that_could_break_a_body_are_refused(field, value):
    with pytest.raises(ConfigError, match=rf"PerturbationBounds\.{field} must"):
        PerturbationBounds(**{field: value})
    with pytest.raises(ConfigError, match=rf"PerturbationBounds\.{field} must"):
        TrueRobotSpec.from_dict({"robot": "panda", "bounds": {field: value}})


def test_largest_bounds_keep_every_body_physical(robots):
    """Independent check (the 4×4 pseudo-inertia J, not the principal-inertia test of the checker): at the
    largest allowed bounds (mass 0.99, inertia 0.33) over 3 robots × 30 seeds, min eig(J)/m > 0 (measured
    4.1e-7 over 100 seeds) and every mass > 0 (smallest ratio to CAD measured 0.012)."""
    bounds = PerturbationBounds(mass=0.99, com=0.05, inertia=0.33)
    for name in ("panda", "b1_z1", "solo12"):
        cad = robots[name]
        for seed in range(30):
            p = make_true_robot(cad, seed=seed, bounds=bounds).robot.inertial_parameters()
            assert np.all(p[:, 0] > 0)
            assert np.all(np.linalg.eigvalsh(pseudo_inertia(p)).min(axis=1) > 0)
    # 1/3 is sharp: T = 1 − b·11ᵀ (every entry within the bound) is singular there
    assert math.isclose(np.linalg.det(np.eye(3) - MAX_INERTIA_BOUND * np.ones((3, 3))), 0.0, abs_tol=1e-15)


def test_consistency_check_rejects_what_unchecked_bounds_produced(panda):
    """`--perturb 5` used to scale masses by 1 + U(-5, 5): the checker refuses such a body (analytic cases)."""
    params = panda.inertial_parameters()
    rng = np.random.default_rng(0)
    loose = SimpleNamespace(mass=5.0, com=0.0, inertia=0.0)  # bypasses PerturbationBounds' validation
    draws = [perturb_body(params[2], rng, loose) for _ in range(20)]
    negative = next(d for d in draws if d[0] < 0)  # a negative mass, as before the fix
    bad = params.copy()
    bad[2] = negative
    with pytest.raises(RobotModelError, match=r"body 'panda_joint3' has mass -"):
        check_physically_consistent(panda.with_inertial_parameters(bad))
    # principal inertias (1, 1, 3)·1e-3 kg·m² break the triangle inequality 3 ≤ 1 + 1
    bad = params.copy()
    bad[4, 4:] = [1e-3, 0, 1e-3, 0, 0, 3e-3]  # Ixx Ixy Iyy Ixz Iyz Izz about the origin, CoM at the origin
    bad[4, 1:4] = 0.0
    with pytest.raises(RobotModelError, match=r"body 'panda_joint5' has principal inertias"):
        check_physically_consistent(panda.with_inertial_parameters(bad), what="x")
    # an exactly massless body passes only when the CAD model has it massless too (a dummy link)
    dummy = params.copy()
    dummy[6] = 0.0
    cad = panda.with_inertial_parameters(dummy)
    check_physically_consistent(cad, cad=cad)
    with pytest.raises(RobotModelError, match=r"body 'panda_joint7' has mass 0 kg"):
        check_physically_consistent(cad, cad=panda)


@pytest.mark.parametrize("kwargs, match", [
    ({"mass": NAN}, "payload mass"), ({"mass": INF}, "payload mass"), ({"mass": 0.0}, "payload mass"),
    ({"mass": -1.0}, "payload mass"), ({"mass": 1.0, "com": (0, NAN, 0)}, "payload com"),
    ({"mass": 1.0, "inertia": ((INF, 0, 0), (0, 1, 0), (0, 0, 1))}, "payload inertia"),
])
def test_payload_must_be_positive_and_finite(kwargs, match):
    with pytest.raises(RobotModelError, match=match):
        Payload(frame="panda_link8", **kwargs)


@pytest.mark.parametrize("key, value", [
    ("seed", -3), ("design_seed", -1), ("seed", 1.5), ("armature", -0.1), ("armature", NAN), ("coulomb", INF),
    ("viscous", [0.1, -0.1, 0, 0, 0, 0, 0]),
])
def test_true_robot_spec_rejects_negative_seeds_and_friction(key, value):
    with pytest.raises(ConfigError, match=rf"true_robot\.{key} must"):
        TrueRobotSpec.from_dict({"robot": "panda", key: value})


def test_make_true_robot_rejects_negative_seeds(panda):
    with pytest.raises(ConfigError, match="seed must be an integer >= 0, got -3"):
        make_true_robot(panda, seed=-3)
    with pytest.raises(ConfigError, match="design_seed must be an integer >= 0"):
        make_true_robot(panda, seed=0, design_seed=-1)
    with pytest.raises(RobotModelError, match="coulomb must be finite and >= 0"):
        make_true_robot(panda, seed=0, coulomb=NAN)


# ---------------------------------------------------------------------- scenario configs
@pytest.mark.parametrize("field, value", [
    ("n_samples", 0), ("n_samples", 1), ("n_samples", -5), ("n_samples", 2.5), ("dt", 0.0), ("dt", -0.1),
    ("dt", NAN), ("dt", INF), ("seed", -3), ("noise_std", INF), ("noise_std", NAN), ("omega_f", NAN),
    ("n_trajectories", 0), ("rest_position", (0.0, NAN, 0, 0, 0, 0, 0)), ("velocity_limits", (NAN,) * 7),
    ("limit_scale", NAN),
])
def test_excitation_config_rejects(field, value):
    with pytest.raises(ConfigError, match=rf"ExcitationConfig\.{field} must"):
        ExcitationConfig.from_dict({field: value})


@pytest.mark.parametrize("field, value", [
    ("duration", 0.0), ("duration", -1.0), ("duration", NAN), ("duration", INF), ("dt", 0.0), ("dt", NAN),
    ("dt", INF), ("seed", -3), ("record_every", 0), ("kp", INF), ("n_trajectories", 0), ("base_height", NAN),
])
def test_free_floating_config_rejects(field, value):
    with pytest.raises(ConfigError, match=rf"FreeFloatingConfig\.{field} must"):
        FreeFloatingConfig.from_dict({field: value})


def test_free_floating_duration_shorter_than_one_sample():
    with pytest.raises(ConfigError, match=r"FreeFloatingConfig\.duration 0.005 s holds fewer than record_every"):
        FreeFloatingConfig(duration=0.005, record_every=10)


# ---------------------------------------------------------------------- the command line
def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("scenario, robot, flags, match", [
    ("excitation", "panda", ["--duration", "-1"], r"--duration -1.0: must be finite and > 0"),
    ("excitation", "panda", ["--perturb", "5"], r"--perturb 5.0: must be in \[0, 1/3\)"),
    ("excitation", "panda", ["--perturb", "0.5"], r"--perturb 0.5: must be in \[0, 1/3\)"),
    ("excitation", "panda", ["--seed", "-3"], r"--seed -3: must be an integer >= 0"),
    ("excitation", "panda", ["--robot-seed", "-1"], r"--robot-seed -1: must be an integer >= 0"),
    ("excitation", "panda", ["--duration", "nan"], r"--duration nan: must be finite"),
    ("excitation", "panda", ["--duration", "inf"], r"--duration inf: must be finite"),
    ("excitation", "panda", ["--duration", "0.1"], r"--duration 0.1 s at dt 0.1 s gives 1 sample\(s\)"),
    ("excitation", "panda", ["--samples", "0"], r"--samples 0: must be an integer >= 1"),
    ("excitation", "panda", ["--samples", "1"], r"ExcitationConfig\.n_samples must be an integer >= 2"),
    ("excitation", "panda", ["--dt", "inf"], r"--dt inf: must be finite"),
    ("excitation", "panda", ["--payload-mass", "nan"], r"--payload-mass nan: must be finite and > 0"),
    ("excitation", "panda", ["--set", "noise_std=Infinity"], r"setting 'noise_std' must be finite"),
    ("excitation", "panda", ["--set", "seed=-2"], r"setting 'seed' must be an integer >= 0"),
    ("free_floating", "go2", ["--duration", "inf"], r"--duration inf: must be finite"),
    ("free_floating", "go2", ["--samples", "0"], r"--samples 0: must be an integer >= 1"),
    ("free_floating", "go2", ["--seed", "-3"], r"--seed -3: must be an integer >= 0"),
    ("free_floating", "go2", ["--duration", "0.005"], r"FreeFloatingConfig\.duration 0.005 s holds fewer"),
    ("contact", "go2", ["--duration", "nan"], r"--duration nan: must be finite"),
])
def test_cli_refuses_invalid_truth(tmp_path, capsys, scenario, robot, flags, match):
    out = tmp_path / "d.npz"
    code = main(["simulate", "--robot", robot, "--scenario", scenario, "--no-progress", "--out", str(out), *flags])
    captured = capsys.readouterr()
    assert code == 2 and not out.exists() and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hybrid-felan simulate: error: ")
    assert re.search(match, lines[0]), lines[0]


@pytest.mark.parametrize("true_robot, match", [
    ({"bounds": {"mass": 5.0}}, r"PerturbationBounds\.mass must be below 1"),
    ({"seed": -3}, r"true_robot\.seed must be an integer >= 0"),
    ({"armature": -1.0}, r"true_robot\.armature must be finite and >= 0"),
])
def test_cli_config_file_bad_truth_leaves_inputs_alone(tmp_path, capsys, true_robot, match):
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps({"robot": "panda", "scenario": "excitation", "true_robot": true_robot,
                                  "simulation": {"n_samples": 5}}))
    before = _digest(config)
    out = tmp_path / "d.npz"
    assert main(["simulate", "--config", str(config), "--no-progress", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err
    assert not out.exists() and _digest(config) == before


def test_cli_largest_allowed_values_simulate(tmp_path, robots):
    """Edges that stay valid: --perturb 0.33 (masses all > 0, inertias physical) and 0.2 s at 0.1 s (2 samples)."""
    out = tmp_path / "edge.npz"
    assert main(["simulate", "--robot", "panda", "--scenario", "excitation", "--duration", "0.2", "--perturb", "0.33",
                 "--seed", "0", "--no-progress", "--out", str(out)]) == 0
    data = TrajectoryDataset.load(out)
    assert len(data) == 2
    params = np.array(data.metadata["simulate"]["true_robot"]["parameters"])
    assert np.all(params[:, 0] > 0) and np.all(np.linalg.eigvalsh(pseudo_inertia(params)).min(axis=1) > 0)


# ---------------------------------------------------------------------- fingerprint
PANDA_FINGERPRINT = "b37f91f664e509e0"  # pin 4.x, example-robot-data's panda.urdf, fingers locked


def _catalogue_copy(tmp_path, name: str, file_name: str | None = None, edit=None) -> RobotModel:
    """The catalogue robot loaded from a copy of its URDF (optionally edited) under tmp_path."""
    cad = RobotModel.from_name(name)
    text = cad.urdf_path.read_text()
    if edit is not None:
        old, new = edit
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / (file_name or f"{name}.urdf")
    path.write_text(text)
    spec = robot_spec(name)
    return RobotModel.from_urdf(path, floating_base=spec.floating_base, locked_joints=spec.locked_joints,
                                contact_frames=spec.contact_frames, end_effector=spec.end_effector)


def test_fingerprint_is_stable_and_ignores_inertias(robots, tmp_path):
    panda = robots["panda"]
    fp = panda.fingerprint()
    assert fp == PANDA_FINGERPRINT and len(fp) == 16 and int(fp, 16) >= 0
    assert RobotModel.from_name("panda").fingerprint() == fp  # loaded twice
    assert _catalogue_copy(tmp_path, "panda").fingerprint() == fp  # another path, same file content
    # perturbed, loaded, with armature and friction: the same robot
    true = make_true_robot(panda, seed=3, bounds=PerturbationBounds(0.3, 0.02, 0.3), armature=0.1, coulomb=0.2,
                           payload=Payload(frame="panda_link8", mass=1.5))
    assert true.robot.fingerprint() == fp
    # an edited inertial (mass, CoM origin) in the URDF is still the same tree
    edited = _catalogue_copy(tmp_path, "panda", "inertia.urdf",
                             ('<origin rpy="0 0 0" xyz="-0.003141 -0.02872  0.003495"/>',
                              '<origin rpy="0 0 0" xyz="-0.013141 -0.02872  0.003495"/>'))
    assert not np.array_equal(edited.inertial_parameters(), panda.inertial_parameters())
    assert edited.fingerprint() == fp


def test_fingerprint_tells_robots_apart(robots, tmp_path):
    prints = {name: r.fingerprint() for name, r in robots.items()}
    assert len(set(prints.values())) == len(prints)  # includes go2/b1, panda/z1, b1/b1_z1
    assert prints["go2"] != prints["b1"] and prints["panda"] != prints["z1"] and prints["b1"] != prints["b1_z1"]
    # a joint origin moved by 1 mm
    moved = _catalogue_copy(tmp_path, "panda", "moved.urdf",
                            ('<origin rpy="1.5707963267948966 0 0" xyz="0 -0.316 0"/>',
                             '<origin rpy="1.5707963267948966 0 0" xyz="0 -0.317 0"/>'))
    assert moved.n_bodies == robots["panda"].n_bodies and moved.fingerprint() != prints["panda"]
    # other locked joints: another tree
    assert RobotModel.from_name("panda", locked_joints=()).fingerprint() != prints["panda"]
    # the go2 saved as b1.urdf is recognised as a go2
    fake = _catalogue_copy(tmp_path, "go2", "b1.urdf")
    assert fake.name == "b1" and fake.n_bodies == robots["b1"].n_bodies
    assert fake.fingerprint() == prints["go2"] != prints["b1"]


def test_fingerprint_round_trip_through_simulate(tmp_path, robots):
    out = tmp_path / "panda.npz"
    assert main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "5", "--no-progress",
                 "--out", str(out)]) == 0
    data = TrajectoryDataset.load(out)
    assert data.metadata[FINGERPRINT_KEY] == robots["panda"].fingerprint()
    check_fingerprint(robots["panda"], data.metadata, f"data set {out}")
    check_fingerprint(_catalogue_copy(tmp_path, "panda"), data.metadata, f"data set {out}")
    with pytest.raises(ConfigError, match=rf"data set .*panda.npz was recorded on a robot with kinematic "
                                          rf"fingerprint {PANDA_FINGERPRINT}; robot 'z1' .*has {robots['z1'].fingerprint()}"):
        check_fingerprint(robots["z1"], data.metadata, f"data set {out}")
    # concatenated parts keep their fingerprints
    both = concatenate([data, simulate_excitation(robots["panda"], ExcitationConfig(n_samples=4))])
    check_fingerprint(robots["panda"], both.metadata, "both")
    with pytest.raises(ConfigError, match=r"both \(part 0\) was recorded on a robot with kinematic fingerprint"):
        check_fingerprint(robots["z1"], both.metadata, "both")


def test_fingerprint_catches_a_go2_named_b1(tmp_path, robots):
    out = tmp_path / "b1.npz"
    assert main(["simulate", "--robot", "b1", "--scenario", "free_floating", "--duration", "0.02", "--no-progress",
                 "--out", str(out)]) == 0
    meta = TrajectoryDataset.load(out).metadata
    check_fingerprint(robots["b1"], meta, "data set b1.npz")
    fake = _catalogue_copy(tmp_path, "go2", "b1.urdf")
    with pytest.raises(ConfigError, match=r"robot 'b1' \(URDF .*b1.urdf\) has " + robots["go2"].fingerprint()):
        check_fingerprint(fake, meta, "data set b1.npz")


def test_check_fingerprint_edge_cases(robots):
    check_fingerprint(robots["panda"], {}, "old data set")  # nothing recorded: nothing to check
    check_fingerprint(robots["panda"], None, "no metadata")
    with pytest.raises(ConfigError, match="'robot_fingerprint' must be a string, got 12"):
        check_fingerprint(robots["panda"], {FINGERPRINT_KEY: 12}, "data set x")


def test_calibrate_refuses_data_of_another_kinematic_tree(tmp_path, capsys):
    """A go2 URDF saved as ``b1.urdf``: same joint names and sizes as b1, so b1's data set passes the name and
    shape checks; the fingerprint recorded by ``simulate`` does not, and nothing is written."""
    from hybrid_felan.tools.cli import main

    data = tmp_path / "b1.npz"
    assert main(["simulate", "--robot", "b1", "--scenario", "free_floating", "--samples", "100", "--out", str(data),
                 "--no-progress"]) == 0
    fake = _catalogue_copy(tmp_path, "go2", "b1.urdf")
    before = data.read_bytes()
    code = main(["calibrate", "--robot", str(fake.urdf_path), "--floating-base", "--data", str(data), "--free", "all",
                 "--out", str(tmp_path / "cal")])
    assert code == 2
    assert "kinematic fingerprint" in capsys.readouterr().err
    assert data.read_bytes() == before and not (tmp_path / "cal").exists()
