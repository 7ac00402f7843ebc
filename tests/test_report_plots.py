"""The comparison report as a user reads it: error charts in % with std error bars, prior values marked,
missing values "n/a" (never a bar), Markdown headers with units and a footnote that agrees with the table.

Checked against an independent truth: the simulated robot's parameters (``make_true_robot``) and the
calibration's own identifiability flags, recomputed here without the report's code.
"""

from __future__ import annotations

import dataclasses
import re

import matplotlib
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.container import ErrorbarContainer  # noqa: E402

from hybrid_felan.calibration import compare, design_excitation, identify, parse_free, sample_dataset  # noqa: E402
from hybrid_felan.calibration.report import figures, panels  # noqa: E402
from hybrid_felan.robots import RobotModel  # noqa: E402
from hybrid_felan.sim.true_robot import Payload, PerturbationBounds, make_true_robot  # noqa: E402

PAYLOAD = Payload("panda_link8", 1.2, (0.01, 0.02, 0.05))
pytestmark = pytest.mark.filterwarnings("ignore::hybrid_felan.calibration.identification.InconsistentPriorWarning")


@pytest.fixture(scope="module")
def panda_payload():
    """The Panda with exact CAD bodies and a 1.2 kg payload; only the payload free (its mass has a std)."""
    panda = RobotModel.from_name("panda")
    true = make_true_robot(panda, seed=7, bounds=PerturbationBounds(0, 0, 0), payload=PAYLOAD)
    free = parse_free(panda, "payload", payload_frame="panda_link8", friction=False, offsets=False)
    traj, _ = design_excitation(panda, free, seed=3, n_candidates=1)
    data = sample_dataset(true, traj, duration=4.0, rate=25.0, noise=0.01, seed=1)
    res = identify(panda, data, free)
    learned = make_true_robot(panda, seed=9).robot  # any Dynamics with chain_inertia stands in for a model
    return panda, true, res, learned


@pytest.fixture(scope="module")
def b1_chain():
    """b1 with the FL chain and the trunk free on 3 s of data: free but not identified bodies, frozen bodies."""
    b1 = RobotModel.from_name("b1")
    true = make_true_robot(b1, seed=2)
    free = parse_free(b1, ["chain:FL", "bodies:root_joint"], friction=False, offsets=False)
    traj, _ = design_excitation(b1, free, seed=0, n_candidates=1)
    res = identify(b1, sample_dataset(true, traj, duration=3.0, rate=20.0, noise=0.01, seed=0), free)
    return b1, true, res


def _bars(ax):
    return [p for p in ax.patches if isinstance(p, matplotlib.patches.Rectangle)]


def _close(figs):
    for f in figs.values():
        plt.close(f)


def test_errors_in_percent_with_the_identified_std_as_error_bars(panda_payload):
    """The payload's carrier and the arm chain: their identified mass error vs the truth, in %, with the
    payload mass's std (from the calibration's flag) as the error bar; measured error ≈ 0.1 %, std ≈ 0.05 %."""
    panda, true, res, learned = panda_payload
    truth = true.true_parameters()
    rep = compare(panda, res, truth=truth, learned=learned)
    k = res.payload_body
    std = res.identifiability.flag("payload.mass").std
    assert std is not None and std > 0
    carrier = rep.bodies[k]
    assert carrier.identified_mass_std == pytest.approx(std, rel=1e-12)
    assert rep.chain("arm").mass_std == pytest.approx(std, rel=1e-12)
    figs = figures(rep)
    try:
        body_mass, body_com = figs["bodies"].axes[:2]
        for ax in figs["bodies"].axes[:2] + figs["chains"].axes[:3]:
            label = ax.get_ylabel()
            assert ("[%]" in label or "[mm]" in label) and "truth" in label, label
        assert "[%]" in body_mass.get_ylabel() and "[mm]" in body_com.get_ylabel()
        # one error bar: the identified carrier; its height is 100 std / true mass and it sits on the error
        (eb,) = [c for c in body_mass.containers if isinstance(c, ErrorbarContainer)]
        segs = eb.lines[2][0].get_segments()
        assert len(segs) == 1
        (x0, lo), (_, hi) = segs[0]
        want = 100 * (carrier.identified_mass - truth[k, 0]) / truth[k, 0]
        assert (lo + hi) / 2 == pytest.approx(want, rel=1e-9)
        assert (hi - lo) / 2 == pytest.approx(100 * std / truth[k, 0], rel=1e-9)
        # the bar under it has the same height (independent truth: the simulated payload mass)
        heights = {round(p.get_x() + p.get_width() / 2, 9): p.get_height() for p in _bars(body_mass)}
        assert heights[round(x0, 9)] == pytest.approx(want, rel=1e-9)
        assert abs(want) < 1.0  # the payload's mass is identified to better than 1 % here
        chain_mass = figs["chains"].axes[0]
        assert [c for c in chain_mass.containers if isinstance(c, ErrorbarContainer)]
        assert not [c for c in figs["chains"].axes[1].containers if isinstance(c, ErrorbarContainer)]
    finally:
        _close(figs)


def test_missing_values_are_na_markers_not_zero_bars(panda_payload, tmp_path):
    """A learned model without the chain and a body without a true mass: no bar there, an "n/a" label."""
    panda, true, res, learned = panda_payload
    rep = compare(panda, res, truth=true.true_parameters(), learned=learned)
    arm = rep.chain("arm")
    no_learned = dataclasses.replace(
        arm, values={k: v for k, v in arm.values.items() if k != "learned"},
        errors={k: v for k, v in arm.errors.items() if k != "learned"})
    no_truth_body = dataclasses.replace(rep.bodies[2], true_mass=None, true_com=None)
    rep = dataclasses.replace(rep, chains=(no_learned,), bodies=rep.bodies[:2] + (no_truth_body,) + rep.bodies[3:])
    series = {s.column: s for s in panels(rep)["chains"][0][3]}
    assert series["learned"].values == (None,)
    figs = figures(rep)
    try:
        ax = figs["chains"].axes[0]
        # columns cad, identified, learned: bars only for the first two; the third slot has "n/a"
        assert len(_bars(ax)) == 2
        assert [t.get_text() for t in ax.texts] == ["n/a"]
        body_ax = figs["bodies"].axes[0]
        n_bodies, n_columns = len(rep.bodies), 2  # CAD and identified against the truth
        assert len(_bars(body_ax)) == n_columns * n_bodies - n_columns  # body 2 has no bar in either column
        centres = sorted(p.get_x() + p.get_width() / 2 for p in _bars(body_ax))
        assert not [x for x in centres if 1.5 < x < 2.5]
        assert [t.get_text() for t in body_ax.texts] == ["n/a", "n/a"]
    finally:
        _close(figs)
    rep.write(tmp_path)
    md = (tmp_path / "comparison.md").read_text()
    head, rows = _table(md, "### Chain masses [kg]")
    assert len(rows) == 1 and dict(zip(head, rows[0]))["learned mass [kg]"] == "n/a"
    assert dict(zip(head, rows[0]))["truth mass [kg]"] != "n/a"


def _table(md: str, heading: str) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the first Markdown table after ``heading``."""
    block = md.split(heading, 1)[1].strip().splitlines()
    rows = []
    for ln in block:
        if ln.startswith("|"):
            rows.append(ln)
        elif rows:
            break
    split = lambda ln: [c.strip() for c in ln.strip("|").split("|")]  # noqa: E731
    return split(rows[0]), [split(r) for r in rows[2:]]


def test_prior_values_are_marked_and_the_footnote_agrees_with_the_table(b1_chain, tmp_path):
    """Bodies whose mass the data did not fix are hatched grey in the chart and spelled out in the table;
    the footnote's counts are the table's (here 0 from data, 4 free but not identified, 9 not free)."""
    b1, true, res = b1_chain
    rep = compare(b1, res, truth=true.true_parameters(), out=tmp_path)
    md = (tmp_path / "comparison.md").read_text()
    head, rows = _table(md, "## Bodies")
    assert head[:4] == ["body", "CAD mass [kg]", "identified mass [kg] (± 1 std)", "true mass [kg]"]
    assert all(re.search(r"\[(kg|%|mm|m|kg·m²)\]", h) for h in head[1:-2]), head
    assert len(rows) == b1.n_bodies
    # independent of the report: the calibration's own flags and free set
    flags = {f.name: f for f in res.identifiability.quantities}
    free = set(res.free.bodies)
    not_identified = [n for n in b1.body_names if n in free and not flags[f"{n}.mass"].identified]
    frozen = [n for n in b1.body_names if n not in free]
    identified = [n for n in b1.body_names if n in free and flags[f"{n}.mass"].identified]
    assert (len(identified), len(not_identified), len(frozen)) == (0, 4, 9)
    source = {r[0]: r[-2] for r in rows}
    assert sorted(n for n, s in source.items() if s == "not identified") == sorted(not_identified)
    assert sorted(n for n, s in source.items() if s == "from prior (not free)") == sorted(frozen)
    cell = {r[0]: r[2] for r in rows}
    assert all(cell[n].endswith("(not identified)") for n in not_identified)
    assert all(cell[n].endswith("(from prior)") for n in frozen)
    note = md.split("Notes: ", 1)[1]
    assert f"{len(identified)} of {b1.n_bodies} body masses were determined by the data" in note
    assert f"{len(not_identified)} were free but not identified: " + ", ".join(not_identified) in note
    assert f"{len(frozen)} were not free" in note
    # the note says frozen masses are CAD's: check that against the table's two columns
    assert "(CAD's value)" in note
    assert all(float(cell[n].split()[0]) == pytest.approx(float(dict((r[0], r[1]) for r in rows)[n]), rel=1e-3)
               for n in frozen)
    # chain tables: masses in kg, errors in %
    assert "### Chain masses [kg]" in md and "### Chain errors vs truth [%]" in md
    ehead, erows = _table(md, "### Chain errors vs truth [%]")
    assert ehead[2:] == ["mass error [%]", "first-moment error [%]", "rotational-inertia error [%]"]
    fl = {r[1]: r for r in erows if r[0] == "FL"}
    want = 100 * (rep.chain("FL").value("identified").mass / true.true_parameters()[1:4, 0].sum() - 1)
    assert float(fl["identified"][2]) == pytest.approx(want, abs=0.01)
    # the summary names the largest identified body-mass error, recomputed from the truth
    errs = {n: 100 * (b.identified_mass - b.true_mass) / b.true_mass for n, b in zip(b1.body_names, rep.bodies)}
    worst = max(errs, key=lambda n: abs(errs[n]))
    assert f"Largest identified body-mass error vs truth: {errs[worst]:+.3g} % ({worst})" in md
    # the chart: hatched grey bars for the identified column exactly where the table says "prior"
    figs = figures(rep)
    try:
        ax = figs["bodies"].axes[0]
        hatched = sorted(round(p.get_x() + p.get_width() / 2) for p in _bars(ax) if p.get_hatch())
        assert hatched == list(range(b1.n_bodies))  # every identified bar (one per body) is prior-dependent
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "value from the prior (not identified / not free)" in labels
        assert all(t.get_rotation() == 45 for t in ax.get_xticklabels())
    finally:
        _close(figs)


def test_without_truth_errors_are_against_cad(b1_chain, tmp_path):
    """No truth: every error (table, chart, JSON) is against CAD, and the report says so."""
    b1, _, res = b1_chain
    rep = compare(b1, res, out=tmp_path)
    assert {r.error_reference for r in rep.chains} == {"cad"}
    md = (tmp_path / "comparison.md").read_text()
    assert "No truth was given: the errors below are deviations from CAD." in md
    head, rows = _table(md, "## Bodies")
    assert "identified mass error vs CAD [%]" in head and "true mass [kg]" not in head
    figs = figures(rep)
    try:
        assert all("vs CAD" in ax.get_ylabel() or "CAD‖" in ax.get_ylabel() for ax in figs["bodies"].axes)
        root = rep.bodies[0]
        bars = _bars(figs["bodies"].axes[0])
        assert len(bars) == b1.n_bodies  # one column (identified)
        assert bars[0].get_height() == pytest.approx(100 * (root.identified_mass / root.cad_mass - 1), rel=1e-9)
    finally:
        _close(figs)
    for name in ("bodies.png", "chains.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
