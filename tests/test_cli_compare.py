"""End to end as a user types it: ``simulate`` -> ``calibrate`` -> ``train`` a hybrid -> ``compare``."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from _model_data import one_torch_thread  # noqa: F401 (autouse fixture)
from hybrid_felan.errors import ConfigError
from hybrid_felan.robots import RobotModel
from hybrid_felan.tools.cli import main

PAYLOAD_MASS = 1.5


@pytest.fixture(scope="module", autouse=True)
def present_commands():
    """The entry point with the subcommands this test uses (independent of others being written)."""
    import hybrid_felan.tools.cli as cli

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "COMMANDS", {k: cli.COMMANDS[k] for k in ("simulate", "calibrate", "train", "compare")})
        yield


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """A payload run of the Panda (CAD bodies exact, a 1.5 kg payload), its calibration and a tiny hybrid."""
    tmp = tmp_path_factory.mktemp("cli_compare")
    data = tmp / "data.npz"
    assert main(["simulate", "--robot", "panda", "--scenario", "excitation", "--samples", "300", "--trajectories",
                 "2", "--perturb", "0", "--perturb-com", "0", "--payload-mass", str(PAYLOAD_MASS),
                 "--payload-com", "0.01", "0.02", "0.05", "--coulomb", "0.1", "--viscous", "0.05",
                 "--no-progress", "--out", str(data)]) == 0
    assert main(["calibrate", "--robot", "panda", "--data", str(data), "--free", "payload",
                 "--out", str(tmp / "cal")]) == 0
    config = {"model": {"family": "hybrid", "settings": {"width": 8, "lm_iterations": 8}}, "robot": "panda",
              "data": {"train": ["data.npz"], "val": None},
              "training": {"epochs": 3, "batch_size": 200, "lr": 1e-2}, "output": "run"}
    (tmp / "train.json").write_text(json.dumps(config))
    assert main(["train", "--config", str(tmp / "train.json")]) == 0
    return tmp


def test_compare_fills_the_learned_rows_and_the_simulated_truth(chain, capsys):
    out = chain / "cmp"
    rc = main(["compare", "--robot", "panda", "--calibration", str(chain / "cal" / "calibration.json"),
               "--model", f"hybrid:{chain / 'run'}", "--true", str(chain / "data.npz"), "--out", str(out)])
    assert rc == 0
    assert "learned" in capsys.readouterr().out
    for name in ("comparison.md", "comparison.json", "bodies.png", "chains.png"):
        assert (out / name).stat().st_size > 0
    report = json.loads((out / "comparison.json").read_text())
    assert report["columns"] == ["cad", "identified", "truth", "learned"]
    assert report["learned_model"] == "hybrid"
    panda = RobotModel.from_name("panda")
    (arm,) = report["chains"]
    learned = arm["values"]["learned"]
    assert np.isfinite(learned["mass"]) and np.isfinite(learned["first_moment"]).all()
    assert np.isfinite(learned["rotational_inertia"]).all()
    assert set(arm["errors"]) == {"cad", "identified", "learned"} and arm["error_reference"] == "truth"
    assert all(np.isfinite(list(e.values())).all() for e in arm["errors"].values())
    # the truth column is the simulated robot: CAD bodies plus the payload, whatever the model learned
    assert arm["values"]["truth"]["mass"] == pytest.approx(panda.total_mass + PAYLOAD_MASS, rel=1e-12)
    true_masses = [b["true_mass"] for b in report["bodies"]]
    np.testing.assert_allclose(np.sum(true_masses), panda.total_mass + PAYLOAD_MASS, rtol=1e-12)
    check_markdown_units((out / "comparison.md").read_text(), report)


#: a numeric Markdown column names its unit in brackets; these are the unitless (text) columns
TEXT_COLUMNS = {"body", "chain", "column", "mass source", "CoM source"}


def check_markdown_units(md: str, report: dict) -> None:
    """Every numeric column of every table of ``comparison.md`` has a unit ([kg], [m], [mm], [%], [kg·m²]),
    the chain-mass table has one column per report column in kg, and its values are the JSON's."""
    headers = [line for i, line in enumerate(md.splitlines()) if line.startswith("| ")
               and md.splitlines()[i + 1].startswith("|---")]
    assert len(headers) >= 4, md
    units = re.compile(r"\[(kg|m|mm|%|kg·m²)\]")
    for header in headers:
        for cell in (c.strip() for c in header.strip("|").split("|")):
            assert cell in TEXT_COLUMNS or units.search(cell), f"no unit in column {cell!r} of {header!r}"
    mass_header = next(h for h in headers if "CAD mass [kg]" in h and "chain" in h)
    wanted = ["CAD mass [kg]", "identified mass [kg] (± 1 std)", "truth mass [kg]", "learned mass [kg]"]
    assert [c.strip() for c in mass_header.strip("|").split("|")][1:5] == wanted[:len(report["columns"])]
    (arm,) = report["chains"]
    row = next(line for line in md.splitlines() if line.startswith("| arm |") and "learned" not in line
               and line.count("|") == mass_header.count("|"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    learned = float(cells[1 + report["columns"].index("learned")])
    assert learned == pytest.approx(arm["values"]["learned"]["mass"], rel=1e-3)
    assert md.count("[kg·m²]") >= 6 and "CoM x [m]" in md


def test_compare_rejects_a_wrong_family_and_a_truth_of_another_robot(chain, capsys):
    rc = main(["compare", "--robot", "panda", "--calibration", str(chain / "cal" / "calibration.json"),
               "--model", f"delan:{chain / 'run'}", "--out", str(chain / "bad")])
    assert rc == 2
    assert "holds a model of family 'hybrid', not 'delan'" in capsys.readouterr().err
    from hybrid_felan.calibration import load_truth

    with pytest.raises(ConfigError, match="is a data set of robot 'panda', not of 'z1'"):
        load_truth(chain / "data.npz", RobotModel.from_name("z1"))


def test_truth_from_a_data_set_a_spec_or_parameters_agree(chain):
    from hybrid_felan.calibration import load_truth
    from hybrid_felan.data import TrajectoryDataset

    panda = RobotModel.from_name("panda")
    from_data = load_truth(chain / "data.npz", panda)
    assert from_data[:, 0].sum() == pytest.approx(panda.total_mass + PAYLOAD_MASS, rel=1e-12)
    spec = TrajectoryDataset.load(chain / "data.npz").metadata["true_robot_spec"]
    (chain / "spec.json").write_text(json.dumps(spec))
    (chain / "params.json").write_text(json.dumps({"parameters": from_data.tolist()}))
    np.testing.assert_array_equal(load_truth(chain / "spec.json", panda), from_data)
    np.testing.assert_array_equal(load_truth(chain / "params.json", panda), from_data)
    (chain / "bad.json").write_text(json.dumps({"masses": [1.0]}))
    with pytest.raises(ConfigError, match="must hold"):
        load_truth(chain / "bad.json", panda)
