"""``hybrid-felan import`` (CSV, the Gaz 2019 folder, a candump log) and ``split``, as a user types them; the Panda
loader's processing moved into ``resample_and_differentiate`` unchanged; the real Panda from its log to a scored
calibration from the command line alone (the benchmark's figure)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, filtfilt

from hybrid_felan.data import TrajectoryDataset, load_panda_gaz2019
from hybrid_felan.robots import RobotModel
from hybrid_felan.tools.cli import main

from conftest import digest_files as _digest, run_cli as _run, shared_data_dir

SIM = ["simulate", "--robot", "panda", "--scenario", "excitation", "--trajectories", "1", "--perturb", "0",
       "--perturb-com", "0", "--set", "noise_std=0", "--no-progress"]


def _write_csv(path: Path, columns: dict, rows: np.ndarray, order: list[str]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(order)
        for i in rows:
            w.writerow([repr(float(columns[n][i])) for n in order])


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """A noise-free Panda excitation at 100 Hz (40 s)."""
    path = tmp_path_factory.mktemp("sim") / "panda.npz"
    assert main([*SIM, "--samples", "4000", "--dt", "0.01", "--out", str(path)]) == 0
    return path


@pytest.fixture(scope="module")
def uneven_csv(sim, tmp_path_factory) -> Path:
    """The simulated run as a CSV: shuffled column order, an unrelated column, 40 % of the rows dropped at random
    (spacing 10 to 80 ms)."""
    data = TrajectoryDataset.load(sim)
    rng = np.random.default_rng(0)
    keep = np.r_[0, np.flatnonzero(rng.random(len(data) - 2) < 0.6) + 1, len(data) - 1]
    columns = {"time": data.t, "note": np.zeros(len(data))}
    for j in range(7):
        columns[f"pos_{j + 1}"] = data.q[:, j]
        columns[f"torque_{j + 1}"] = data.tau[:, j]
    order = list(columns)
    rng.shuffle(order)
    path = tmp_path_factory.mktemp("csv") / "panda.csv"
    _write_csv(path, columns, keep, order)
    assert np.diff(data.t[keep]).max() > 0.05  # really uneven
    return path


CSV_ARGS = ["--robot", "panda", "--map", "q=pos_1..pos_7", "--map", "tau=torque_1..torque_7", "--time-column", "time"]


def test_csv_round_trip(sim, uneven_csv, tmp_path, capsys):
    """Import of the uneven CSV onto the original 10 ms grid against the simulator's own q, v, a, τ.

    Measured: |Δq| 2.8e-5 rad, |Δτ| 1.2e-3 N·m (linear interpolation across the dropped rows); away from the
    first and last 2 s (the zero-phase filter's edges) |Δv| 1.6e-5 rad/s and |Δa| 1.3e-4 rad/s² (max |a| 0.04).
    """
    out = tmp_path / "imported.npz"
    rc, stdout, err = _run(["import", "--csv", uneven_csv, *CSV_ARGS, "--dt", "0.01", "--cutoff-hz", "1",
                            "--out", out], capsys)
    assert rc == 0, err
    truth, data = TrajectoryDataset.load(sim), TrajectoryDataset.load(out)
    assert len(data) == len(truth) and np.allclose(data.t, truth.t, atol=1e-9)
    inner = slice(200, len(data) - 200)
    assert np.abs(data.q - truth.q).max() < 1e-4
    assert np.abs(data.tau - truth.tau).max() < 5e-3
    assert np.abs(data.v - truth.v)[inner].max() < 1e-4
    assert np.abs(data.a - truth.a)[inner].max() < 1e-3
    meta = data.metadata
    assert meta["robot_fingerprint"] == RobotModel.from_name("panda").fingerprint()
    assert meta["imported"]["columns"]["q"] == [f"pos_{j}" for j in range(1, 8)]
    assert meta["imported"]["file"] == str(uneven_csv) and "cutoff 1.0 Hz" in meta["processing"]
    assert "velocity = np.gradient of q" in meta["processing"]


def test_csv_given_velocity_is_filtered_and_kept(sim, tmp_path, capsys):
    """With ``--map v=``: the velocity is the given one, filtered (kept unfiltered in extras), as the Panda loader."""
    data = TrajectoryDataset.load(sim)
    cols = {"t": data.t, **{f"q{j}": data.q[:, j - 1] for j in range(1, 8)},
            **{f"v{j}": data.v[:, j - 1] for j in range(1, 8)}, **{f"tau{j}": data.tau[:, j - 1] for j in range(1, 8)}}
    path = tmp_path / "v.csv"
    _write_csv(path, cols, np.arange(len(data)), list(cols))
    out = tmp_path / "v.npz"
    rc, _, err = _run(["import", "--csv", path, "--robot", "panda", "--map", "q=q1..q7", "--map", "v=v1..v7",
                       "--map", "tau=tau1..tau7", "--out", out], capsys)
    assert rc == 0, err
    got = TrajectoryDataset.load(out)
    b, a = butter(4, 5.0 / 50.0)  # independent: scipy on the original grid (dt = median spacing = 10 ms)
    np.testing.assert_allclose(got.v, filtfilt(b, a, data.v, axis=0), atol=1e-12)
    np.testing.assert_allclose(got.extras["velocity_measured"], data.v, atol=1e-12)
    np.testing.assert_allclose(got.a, np.gradient(got.v, 0.01, axis=0), atol=1e-12)


# ---------------------------------------------------------------------------------------- bad input
def _bad_csv(tmp: Path, case: str) -> Path:
    path = tmp / "bad.csv"
    t = np.arange(40) * 0.01
    header = ["t", *[f"q{j}" for j in range(1, 8)], *[f"tau{j}" for j in range(1, 8)]]
    rows = [[f"{x:.3f}"] + ["0.1"] * 14 for x in t]
    if case == "empty":
        path.write_text("")
        return path
    if case == "not-text":
        path.write_bytes(b"t,q1\n\xff\xfe\x00\x01\n")
        return path
    if case == "non-numeric":
        rows[4][3] = "abc"
    if case == "non-finite":
        rows[6][9] = "nan"
    if case == "non-increasing":
        rows[5][0] = rows[4][0]
    if case == "header-only":
        rows = []
    if case == "too-few":
        rows = rows[:10]
    if case == "ragged":
        rows[2] = rows[2][:-1]
    path.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")
    return path


MAP = ["--map", "q=q1..q7", "--map", "tau=tau1..tau7"]
BAD = {
    "empty": ([], r"is empty: no header row"),
    "not-text": ([], r"bad\.csv is not readable text"),
    "header-only": ([], r"has a header but no data rows"),
    "non-numeric": ([], r"data row 5 \(line 6\), column 'q3': 'abc' is not a number"),
    "non-finite": ([], r"data row 7 \(line 8\), column 'tau2': non-finite value 'nan'"),
    "non-increasing": ([], r"time is not strictly increasing at sample 5 \(t\[4\] = 0\.04, t\[5\] = 0\.04\)"),
    "too-few": ([], r"the order-4 zero-phase filter needs more than 15"),
    "ragged": ([], r"data row 3 \(line 4\): 14 cells, the header has 15"),
    "missing-column": (["--map", "q=q1..q8", "--map", "tau=tau1..tau7"], r"robot 'panda' has nq = 7; the column map gives "
                                                                  r"'q' 8 columns"),
    "absent-column": (["--map", "q=j1..j7", "--map", "tau=tau1..tau7"], r"has no columns 'j1', 'j2'.*; available columns: t, q1, q2"),
    "no-tau": (["--map", "q=q1..q7"], r"the column map has no 'tau'"),
    "unknown-quantity": (["--map", "qd=q1..q7", "--map", "tau=tau1..tau7"], r"unknown quantity 'qd'; valid quantities: q, v, a, tau"),
    "twice": (["--map", "q=q1..q7", "--map", "tau=q1..q7"], r"column 'q1' is mapped to both 'q' and 'tau'"),
    "cutoff": (["--cutoff-hz", "80"], r"bad\.csv: cutoff_hz must be in \(0, (50\.0|49\.9\d+)\) for dt = 0\.0100"),
    "no-robot": (["--robot", None], r"--csv needs --robot"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_csv_bad_input(case, tmp_path, capsys):
    extra, message = BAD[case]
    path = _bad_csv(tmp_path, case if case in ("empty", "not-text", "non-numeric", "non-finite", "non-increasing",
                                                "header-only", "too-few", "ragged") else "ok")
    args = ["import", "--csv", path, "--out", tmp_path / "out.npz"]
    robot = ["--robot", "panda"]
    if "--robot" in extra:
        i = extra.index("--robot")
        robot, extra = ([] if extra[i + 1] is None else extra[i:i + 2]), extra[:i] + extra[i + 2:]
    maps = extra if "--map" in extra else MAP + extra
    before = _digest([path])
    rc, stdout, err = _run([*args, *robot, *maps], capsys)
    assert rc == 2
    assert err.startswith("hybrid-felan import: error: ") and err.count("\n") == 1
    assert __import__("re").search(message, err), err
    assert _digest([path]) == before
    assert not (tmp_path / "out.npz").exists() and not list(tmp_path.glob(".out.npz*"))


def test_import_output_rules(uneven_csv, tmp_path, capsys):
    """An existing output needs --force; the input is never the output, even with --force."""
    out = tmp_path / "d.npz"
    out.write_bytes(b"previous")
    before = _digest([uneven_csv, out])
    rc, _, err = _run(["import", "--csv", uneven_csv, *CSV_ARGS, "--out", out], capsys)
    assert rc == 2 and "exists: choose another --out or pass --force" in err
    same = tmp_path / "in.npz"
    same.write_bytes(uneven_csv.read_bytes())
    rc, _, err = _run(["import", "--csv", same, *CSV_ARGS, "--out", same, "--force"], capsys)
    assert rc == 2 and "would overwrite its input" in err
    assert _digest([uneven_csv, out]) == before
    rc, _, err = _run(["import", "--gaz2019", tmp_path, "--robot", "z1", "--out", tmp_path / "g.npz"], capsys)
    assert rc == 2 and "--robot must be panda, got 'z1'" in err
    rc, _, err = _run(["import", "--csv", uneven_csv, "--gaz2019", tmp_path, "--out", tmp_path / "g.npz"], capsys)
    assert rc == 2 and "give one source" in err


# ---------------------------------------------------------------------------------------- candump
@pytest.fixture(scope="module")
def can_log(tmp_path_factory):
    """``encode-can`` (realistic defaults: jitter, the DBC's fixed point) of a 2-s Panda excitation at 1 kHz."""
    folder = tmp_path_factory.mktemp("can")
    assert main([*SIM, "--samples", "2000", "--dt", "0.001", "--out", str(folder / "p.npz")]) == 0
    assert main(["encode-can", "--data", str(folder / "p.npz"), "--out", str(folder / "run.log")]) == 0
    return folder / "run.log"


def test_candump_against_truth(can_log, tmp_path, capsys):
    """Joint side of the log, tick by tick, against ``run.truth.npz`` within the encoding's resolution.

    The reply fields truncate toward their minimum (``protocol``): q reads 0 to 1 LSB low (16 bits over
    ±12.5 rad motor side / gear), τ within 1 LSB (12 bits over ±18 N·m · gear) plus one tick of change, the
    filtered velocity within 1.1 LSB (12 bits over ±65 rad/s / gear; measured 1.06). A tick holds the frames up
    to it, so a sample can lead or lag by one tick of motion.
    """
    out = tmp_path / "can.npz"
    rc, _, err = _run(["import", "--candump", can_log, "--out", out], capsys)
    assert rc == 0, err
    data, truth = TrajectoryDataset.load(out), TrajectoryDataset.load(can_log.with_name("run.truth.npz"))
    gear = np.array([j["gear_ratio"] for j in json.loads(can_log.with_name("run.mapping.json").read_text())["joints"]])
    lsb_q, lsb_v, lsb_tau = 25 / 65535 / gear, 130 / 4095 / gear, 36 / 4095 * gear
    n = len(data)
    assert n >= len(truth) - 2 and data.metadata["imported"]["format"] == "candump"
    assert np.isclose(data.metadata["dt"], 1e-3)
    step_q = np.abs(np.diff(truth.q, axis=0)).max(axis=0)
    step_tau = np.abs(np.diff(truth.tau, axis=0)).max(axis=0)
    dq = data.q - truth.q[:n]
    assert (dq >= -lsb_q - step_q - 1e-12).all() and (dq <= step_q + 1e-12).all()
    assert (np.abs(data.tau - truth.tau[:n]) <= lsb_tau + step_tau + 1e-9).all()
    assert (np.abs(data.v - truth.v[:n]).max(axis=0) <= 1.1 * lsb_v).all()
    assert data.metadata["robot_fingerprint"] == RobotModel.from_name("panda").fingerprint()


def test_candump_bad_input(can_log, tmp_path, capsys):
    before = _digest(can_log.parent.iterdir())
    rc, _, err = _run(["import", "--candump", can_log, "--robot", "z1", "--out", tmp_path / "c.npz"], capsys)
    assert rc == 2 and "is of robot 'panda', not 'z1'" in err
    lone = tmp_path / "lone.log"
    lone.write_bytes(can_log.read_bytes())
    rc, _, err = _run(["import", "--candump", lone, "--robot", "b1", "--out", tmp_path / "c.npz"], capsys)
    assert rc == 2 and "no tick at which every joint and the IMU has reported (never heard: FR_hip_joint" in err
    empty = tmp_path / "empty.log"
    empty.write_text("")
    rc, _, err = _run(["import", "--candump", empty, "--robot", "panda", "--out", tmp_path / "c.npz"], capsys)
    assert rc == 2 and "no tick at which every joint has reported" in err
    assert not (tmp_path / "c.npz").exists() and _digest(can_log.parent.iterdir()) == before


def test_candump_floating_base_against_truth(tmp_path, capsys):
    """``simulate-can`` (B1, weight shift, noiseless IMU and timing; the DBC's fixed point stays): joints as above,
    the base orientation from the IMU within 1e-4 rad (measured 5.0e-5), the filtered velocities against the
    truth through the same 5 Hz zero-phase filter (scipy): joints within 1 LSB (measured 0.99), the base's
    angular velocity within 1e-3 rad/s (measured 6.0e-4); the unmeasured base position and linear velocity are
    zeros, said by a warning and the metadata."""
    from scipy.spatial.transform import Rotation

    log = tmp_path / "b1.log"
    assert main(["simulate-can", "--robot", "b1", "--scenario", "weight_shift", "--duration", "1", "--noiseless",
                 "--no-progress", "--out", str(log)]) == 0
    with pytest.warns(UserWarning, match="does not carry the base position or the base linear velocity"):
        rc, _, err = _run(["import", "--candump", log, "--out", tmp_path / "b1.npz"], capsys)
    assert rc == 0, err
    data, truth = TrajectoryDataset.load(tmp_path / "b1.npz"), TrajectoryDataset.load(tmp_path / "b1.truth.npz")
    gear = np.array([j["gear_ratio"] for j in json.loads((tmp_path / "b1.mapping.json").read_text())["joints"]])
    lsb_q, lsb_v = 25 / 65535 / gear, 130 / 4095 / gear
    n = len(data)
    assert n >= len(truth) - 2
    step_q = np.abs(np.diff(truth.q[:, 7:], axis=0)).max(axis=0)
    dq = data.q[:, 7:] - truth.q[:n, 7:]
    assert (dq >= -lsb_q - step_q - 1e-12).all() and (dq <= step_q + 1e-12).all()
    angle = (Rotation.from_quat(data.q[:, 3:7]).inv() * Rotation.from_quat(truth.q[:n, 3:7])).magnitude()
    assert angle.max() < 1e-4
    b, a = butter(4, 5.0 / 500.0)
    v_true = filtfilt(b, a, truth.v[:n], axis=0)
    assert (np.abs(data.v[:, 6:] - v_true[:, 6:]).max(axis=0) <= 1.05 * lsb_v).all()
    assert np.abs(data.v[:, 3:6] - v_true[:, 3:6]).max() < 1e-3
    assert not data.q[:, :3].any() and not data.v[:, :3].any()
    assert data.metadata["imported"]["unmeasured"] == ["base position (zeros)", "base linear velocity (zeros)"]


# ---------------------------------------------------------------------------------------- the Panda loader
def _independent_panda(folder: Path, dt=1e-3, cutoff=5.0, order=4):
    """The loader's processing written out with numpy / scipy alone (as it was before the refactor)."""
    t_raw = np.loadtxt(folder / "exciting_traj_time.txt")
    q_raw, v_raw, tau_raw = (np.loadtxt(folder / f"exciting_traj_{k}.txt").reshape(-1, 7)
                             for k in ("positions", "velocity", "torques"))
    t = np.arange(t_raw[0], t_raw[-1] + 0.5 * dt, dt)
    t = t[t <= t_raw[-1]]
    q, v, tau = (np.stack([np.interp(t, t_raw, x[:, j]) for j in range(7)], axis=1) for x in (q_raw, v_raw, tau_raw))
    b, a = butter(order, cutoff / (0.5 / dt))
    vf = filtfilt(b, a, v, axis=0)
    return t, q, vf, np.gradient(vf, dt, axis=0), tau, v


def _synthetic_panda(root: Path) -> Path:
    rng = np.random.default_rng(3)
    root.mkdir()
    n = 300
    t = np.r_[0.0, np.cumsum(rng.uniform(0.7e-3, 1.3e-3, n - 1))]
    for name, x in (("time", t), ("positions", rng.normal(size=(n, 7))), ("velocity", rng.normal(size=(n, 7))),
                    ("torques", rng.normal(size=(n, 7)))):
        np.savetxt(root / f"exciting_traj_{name}.txt", x.reshape(-1), fmt="%.9g")
    return root


@pytest.mark.parametrize("settings", [{}, {"dt": 2e-3, "cutoff_hz": 3.0, "filter_order": 2}])
def test_panda_loader_bit_identical(tmp_path, settings):
    """``load_panda_gaz2019`` (now through ``resample_and_differentiate``) equals the processing written out
    independently, bit for bit, on a synthetic log and on the real one when present."""
    folders = [_synthetic_panda(tmp_path / "syn")]
    shared = shared_data_dir()
    if shared is not None and (shared / "panda_gaz2019").is_dir():
        folders.append(shared / "panda_gaz2019")
    for folder in folders:
        data = load_panda_gaz2019(folder, **settings)
        t, q, v, a, tau, v_meas = _independent_panda(folder, settings.get("dt", 1e-3), settings.get("cutoff_hz", 5.0),
                                                     settings.get("filter_order", 4))
        for got, want in ((data.t, t), (data.q, q), (data.v, v), (data.a, a), (data.tau, tau),
                          (data.extras["velocity_measured"], v_meas)):
            assert got.dtype == want.dtype and np.array_equal(got, want)


# ---------------------------------------------------------------------------------------- split
def test_split_by_time_per_trajectory(tmp_path, capsys):
    """Each trajectory is cut at the same fraction of its samples; ``--every`` subsamples first."""
    path = tmp_path / "two.npz"
    assert main([*SIM[:6], "2", *SIM[7:], "--samples", "100", "--out", str(path)]) == 0
    before = _digest([path])
    rc, stdout, err = _run(["split", "--data", path, "--train-fraction", "0.7", "--every", "2",
                            "--out-train", tmp_path / "tr.npz", "--out-test", tmp_path / "te.npz"], capsys)
    assert rc == 0, err
    data = TrajectoryDataset.load(path)
    train, test = TrajectoryDataset.load(tmp_path / "tr.npz"), TrajectoryDataset.load(tmp_path / "te.npz")
    for k in (0, 1):
        t = data.t[::2][data.trajectory[::2] == k]  # both trajectories have 100 samples: every 2nd keeps 50
        np.testing.assert_array_equal(train.t[train.trajectory == k], t[:35])
        np.testing.assert_array_equal(test.t[test.trajectory == k], t[35:])
    assert train.metadata["split"]["every"] == 2 and test.metadata["split"]["part"] == "test"
    for args, message in (
        (["--train-fraction", "1.0"], r"--train-fraction must be in \(0, 1\), got 1"),
        (["--every", "0"], r"--every must be a positive integer, got 0"),
        (["--every", "150"], r"trajectory 0 has 1 sample after --every 150; --train-fraction 0.6 leaves one part"),
    ):
        rc, _, err = _run(["split", "--data", path, *args, "--out-train", tmp_path / "a.npz",
                           "--out-test", tmp_path / "b.npz"], capsys)
        assert rc == 2 and __import__("re").search(message, err), err
    rc, _, err = _run(["split", "--data", path, "--out-train", path, "--out-test", tmp_path / "b.npz",
                       "--force"], capsys)
    assert rc == 2 and "would overwrite its input" in err
    assert _digest([path]) == before and not (tmp_path / "a.npz").exists() and not (tmp_path / "b.npz").exists()


# ---------------------------------------------------------------------------------------- the real Panda
def test_real_panda_chain_reproduces_benchmark(tmp_path, capsys):
    """import --gaz2019 → split --every 5 --train-fraction 0.6 → calibrate (the benchmark's settings) → score:
    the benchmark's test nMSE (tools/benchmarks/results/calibration_panda_real.json, 'identified (lmi)':
    0.013270; this chain measured 0.0132702, CAD 0.3133)."""
    shared = shared_data_dir()
    if shared is None or not (shared / "panda_gaz2019").is_dir():
        pytest.skip("../shared/data/panda_gaz2019 is absent (a fresh clone has no reference data sets)")
    folder = shared / "panda_gaz2019"
    before = _digest(folder.iterdir())
    d = tmp_path
    steps = [
        ["import", "--gaz2019", folder, "--out", d / "panda.npz"],
        ["split", "--data", d / "panda.npz", "--train-fraction", "0.6", "--every", "5",
         "--out-train", d / "train.npz", "--out-test", d / "test.npz"],
        ["calibrate", "--robot", "panda", "--data", d / "train.npz", "--free", "all", "--weights", "auto",
         "--prior-weight", "1e-4", "--box-margin", "0.02", "--mass-bounds", "0.5", "2.0", "--out", d / "cal"],
        ["score", "--calibration", d / "cal" / "calibration.json", "--data", d / "test.npz"],
    ]
    for step in steps:
        rc, stdout, err = _run(step, capsys)
        assert rc == 0, (step[0], err)
    assert "mean (joints)" in stdout
    scores = json.loads((d / "cal" / "scores_test.json").read_text())
    assert scores["n_samples"] == 1680 and scores["rows"] == list(range(7))
    assert scores["calibrated"]["nmse_mean"] == pytest.approx(0.013270, abs=2e-5)
    assert scores["cad"]["nmse_mean"] == pytest.approx(0.3133, abs=1e-3)
    assert not scores["worse_than_mean"]
    assert _digest(folder.iterdir()) == before
