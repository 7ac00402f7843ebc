"""Mass bounds relative to CAD, a total mass within a tolerance, the prior weight: identification and CLI.

The truth is a simulated Panda whose bodies are CAD's scaled (a wrong CAD); its generalised forces
(``TrueRobot.generalized_forces``, Pinocchio's RNEA of the true model) are the independent reference.
No collision boxes here: the Panda's CAD links 1 and 2 do not fit their own geometry (DESIGN.md), which would
keep even the exact truth from being reproduced.
"""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest

from hybrid_felan.calibration import design_excitation, identify, parse_free, sample_dataset
from hybrid_felan.calibration.identification import AT_BOUND_NOTE, DEFAULT_MASS_BOUNDS
from hybrid_felan.calibration.solver import IdentificationError
from hybrid_felan.errors import ConfigError
from hybrid_felan.sim.true_robot import TrueRobot
from hybrid_felan.tools.cli import main


def _truth(panda, scales: dict) -> TrueRobot:
    params = panda.inertial_parameters().copy()
    for body, s in scales.items():
        params[body] *= s  # π scaled: mass, CoM and inertia of a denser body, still consistent
    return TrueRobot(robot=panda.with_inertial_parameters(params), cad=panda, coulomb=np.zeros(7), viscous=np.zeros(7))


@pytest.fixture(scope="module")
def free(panda):
    return parse_free(panda, "all", friction=False, offsets=False)


@pytest.fixture(scope="module")
def trajectory(panda, free):
    return design_excitation(panda, free, seed=0, n_candidates=2)[0]


@pytest.fixture(scope="module")
def heavy_link7(panda, trajectory):
    """Truth with link 7 four times CAD's: outside the default bounds."""
    return sample_dataset(_truth(panda, {6: 4.0}), trajectory, duration=10.0, rate=30.0, noise=0.0, seed=0)


def _identify(panda, data, free, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return identify(panda, data, free, boxes=None, **kw)


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def test_default_bounds_hold_on_a_wrong_cad_and_the_binding_one_is_flagged(panda, free, heavy_link7):
    """Link 7 is 4x CAD in the truth. Unbounded, the fit puts it above 2x (measured 2.1x);
    with the default 0.5..2 bounds every mass stays inside (to 1e-9 relative), link 7 sits at its upper bound,
    is flagged, and the fit pays for it (measured 6.5e-3 N·m against 7.6e-4 unbounded: 8.6x; asserted > 5x)."""
    cad = panda.inertial_parameters()[:, 0]
    free_fit = _identify(panda, heavy_link7, free, mass_bounds=None)
    assert free_fit.parameters[6, 0] / cad[6] > 2.0
    bounded = _identify(panda, heavy_link7, free)
    assert bounded.certificate.certified
    ratio = bounded.parameters[:, 0] / cad
    lo, hi = DEFAULT_MASS_BOUNDS
    assert np.all(ratio >= lo * (1 - 1e-9)) and np.all(ratio <= hi * (1 + 1e-9)), ratio
    table = bounded.mass_table()
    row = {b["body"]: b for b in table["bodies"]}["panda_joint7"]
    assert row["at_bound"] == "upper" and row["note"] == AT_BOUND_NOTE
    assert row["upper"] == pytest.approx(2.0 * cad[6], rel=1e-12)
    assert row["cad_mass"] == pytest.approx(cad[6], rel=1e-12)
    assert row["ratio"] == pytest.approx(bounded.parameters[6, 0] / cad[6], rel=1e-12)
    assert "panda_joint7" in bounded.bodies_at_bound
    assert _rms(bounded.fit_rmse) > 5 * _rms(free_fit.fit_rmse)
    # bodies that are not at a bound are not flagged
    for b in table["bodies"]:
        if b["at_bound"] is None:
            assert lo * b["cad_mass"] * 1.001 < b["mass"] < hi * b["cad_mass"] * 0.999


def test_an_in_bounds_truth_is_still_reproduced_with_the_default_bounds(panda, free, trajectory):
    """Links 4, 6, 7 at 1.4, 0.7, 1.2x CAD: with the default bounds the identified robot predicts the truth's
    generalised forces on a later, unseen stretch of the trajectory to 1e-5 of their RMS (measured 2.1e-6, as
    unbounded; link 2, whose mass these data leave free, ends at its bound)."""
    true = _truth(panda, {3: 1.4, 5: 0.7, 6: 1.2})
    data = sample_dataset(true, trajectory, duration=10.0, rate=30.0, noise=0.0, seed=0)
    test = sample_dataset(true, trajectory, duration=3.0, rate=30.0, noise=0.0, seed=1, t0=10.0)
    res = _identify(panda, data, free)
    assert res.certificate.certified
    err = res.predict(panda, test.q, test.v, test.a) - test.extras["tau_true"]
    assert _rms(err) < 1e-5 * _rms(test.extras["tau_true"])


def test_a_total_mass_with_a_tolerance_bounds_the_total(panda, free, heavy_link7):
    """A datasheet total 30 % above CAD's within ±5 %: without it the total ends at 1.135x CAD's (the
    fixed-base data do not pin the total: link 1's mass is invisible), with it inside [1.235, 1.365]x
    (measured 1.2376x); the certificate names the row. Tolerance 0 makes it an equality (to 1e-9 relative)."""
    cad_total = float(panda.inertial_parameters()[:, 0].sum())
    free_total = _identify(panda, heavy_link7, free, mass_bounds=(0.5, 3.0)).mass_table()["total"]["mass"]
    assert free_total < 1.235 * cad_total
    res = _identify(panda, heavy_link7, free, mass_bounds=(0.5, 3.0), total_mass=1.3 * cad_total,
                    total_mass_tolerance=0.05)
    total = res.mass_table()["total"]
    assert total["cad_mass"] == pytest.approx(cad_total, rel=1e-12)
    assert (total["lower"], total["upper"]) == pytest.approx((1.235 * cad_total, 1.365 * cad_total), rel=1e-12)
    assert 1.235 * cad_total * (1 - 1e-9) <= total["mass"] <= 1.365 * cad_total * (1 + 1e-9)
    assert res.certificate.constraint_residuals[f"total_mass>={1.235 * cad_total:g}"] <= 1e-8
    exact = _identify(panda, heavy_link7, free, mass_bounds=(0.5, 3.0), total_mass=1.3 * cad_total)
    assert exact.mass_table()["total"]["mass"] == pytest.approx(1.3 * cad_total, rel=1e-9)


def test_bounds_that_cannot_meet_the_total_mass_are_refused_before_solving(panda, free, heavy_link7):
    cad_total = float(panda.inertial_parameters()[:, 0].sum())
    with pytest.raises(IdentificationError, match=r"infeasible mass bounds.*total.*widen"):
        _identify(panda, heavy_link7, free, mass_bounds=(0.5, 1.0), total_mass=1.5 * cad_total)


@pytest.mark.parametrize("kw, match", [
    ({"mass_bounds": (2.0, 1.0)}, r"mass_bounds must satisfy 0 <= lo < hi.*\(2, 1\)"),
    ({"mass_bounds": (-1.0, 1.0)}, r"mass_bounds must satisfy"),
    ({"mass_bounds": (0.5,)}, r"mass_bounds must be two fractions"),
    ({"total_mass": 20.0, "total_mass_tolerance": 1.5}, r"total_mass_tolerance must be in \[0, 1\)"),
    ({"total_mass": -3.0}, r"total_mass must be a positive mass"),
])
def test_bad_bounds_are_config_errors(panda, free, heavy_link7, kw, match):
    with pytest.raises(ConfigError, match=match):
        _identify(panda, heavy_link7, free, **kw)


# ---------------------------------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def data_file(heavy_link7, tmp_path_factory):
    path = tmp_path_factory.mktemp("bounds") / "data.npz"
    heavy_link7.save(path)
    return path


def _calibrate(data_file, out, *extra):
    return main(["calibrate", "--robot", "panda", "--data", str(data_file), "--free", "all", "--no-friction",
                 "--no-boxes", "--out", str(out), *extra])


def test_cli_reports_masses_beside_cad_and_flags_the_bound(panda, data_file, tmp_path, capsys):
    out = tmp_path / "out"
    assert _calibrate(data_file, out, "--mass-bounds", "0.5", "2") == 0
    printed = capsys.readouterr().out
    line = next(x for x in printed.splitlines() if x.strip().startswith("panda_joint7 "))
    assert AT_BOUND_NOTE + " (upper)" in line and "ratio  2.000" in line
    d = json.loads((out / "calibration.json").read_text())
    cad = panda.inertial_parameters()[:, 0]
    rows = d["masses"]["bodies"]
    np.testing.assert_allclose([b["cad_mass"] for b in rows], cad, rtol=1e-12)
    np.testing.assert_allclose([b["ratio"] for b in rows], np.array([b["mass"] for b in rows]) / cad, rtol=1e-12)
    assert d["masses"]["bounds"] == [0.5, 2.0]
    assert "panda_joint7" in [b["body"] for b in rows if b["at_bound"] == "upper"]
    assert d["masses"]["total"]["cad_mass"] == pytest.approx(cad.sum(), rel=1e-12)


@pytest.mark.parametrize("extra, match", [
    (["--mass-bounds", "0.5", "0.6", "--total-mass", "100"], r"infeasible mass bounds: .* 100\.\.100 kg"),
    (["--mass-bounds", "2", "1"], r"--mass-bounds LO HI must satisfy 0 <= LO < HI .*got 2 1"),
    (["--prior-weight", "1e-4", "--regularization", "1e-6"], r"--prior-weight 0.0001 and --regularization 1e-06"),
    (["--total-mass-tolerance", "0.1"], r"--total-mass-tolerance needs --total-mass"),
    (["--box-margin", "-0.1"], r"--box-margin must be a length >= 0"),
])
def test_cli_bad_or_infeasible_bounds_exit_2_and_write_nothing(data_file, tmp_path, capsys, extra, match):
    out = tmp_path / "out"
    assert _calibrate(data_file, out, *extra) == 2
    err = capsys.readouterr().err
    assert len([x for x in err.splitlines() if "error" in x]) == 1
    assert re.search(match, err), err
    assert not out.exists() or not any(out.iterdir())


def test_cli_help_default_is_the_api_default():
    from hybrid_felan.tools.commands import calibrate

    assert calibrate.DEFAULT_MASS_BOUNDS == DEFAULT_MASS_BOUNDS


def test_real_panda_with_default_bounds_is_believable_and_fits(panda):
    """Issue 10's target on the real Panda (Gaz et al. 2019), the benchmark's split and metric (every 5th
    sample, first 60 % in time to train, nMSE_j = MSE_j / Var(τ_j) on the rest, mean over joints; weights
    auto, prior weight 1e-4, boxes grown by 0.02 m): with the default bounds every link mass within a factor
    2 of CAD (measured 0.85..2.00, link 2 at its bound), the total within 10 % (measured -1.3 %), the test
    nMSE at most 1.1 x 0.0133 (measured 0.01327; unbounded 0.01327 with link 2 at 16x CAD and 24.9 kg)."""
    from hybrid_felan.calibration import SolverSettings
    from hybrid_felan.data.loaders import load_panda_gaz2019
    from tests.conftest import shared_data_dir

    folder = shared_data_dir()
    if folder is None or not (folder / "panda_gaz2019").is_dir():
        pytest.skip("shared data folder panda_gaz2019 absent")
    data = load_panda_gaz2019(folder / "panda_gaz2019")
    train, test = data.select(np.arange(0, len(data), 5)).split_by_time(0.6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = identify(panda, train, parse_free(panda, "all"), box_margin=0.02, weights="auto",
                       settings=SolverSettings(regularization=1e-4))
    assert res.certificate.certified
    table = res.mass_table()
    ratios = np.array([b["ratio"] for b in table["bodies"]])
    assert np.all(ratios >= 0.5 * (1 - 1e-9)) and np.all(ratios <= 2.0 * (1 + 1e-9)), ratios
    assert abs(table["total"]["ratio"] - 1.0) <= 0.10
    pred = res.predict(panda, test.q, test.v, test.a)
    nmse = np.mean((pred - test.tau) ** 2, axis=0) / np.var(test.tau, axis=0)
    assert nmse.mean() <= 1.1 * 0.0133
