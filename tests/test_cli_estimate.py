"""The online job from the command line, chained as a user types it: ``simulate-can`` writes a CAN log with its
truth and mapping, ``estimate`` reads them back and scores the EKF and its baselines against MuJoCo's forces;
bad input exits 2 with a message and leaves the inputs and any earlier output untouched."""

from __future__ import annotations

import csv
import json
import re
import shutil

import numpy as np
import pytest

from hybrid_felan.data import TrajectoryDataset
from hybrid_felan.tools.cli import main


@pytest.fixture(scope="module")
def lift(tmp_path_factory):
    """2.2 s of the true b1 (CAD ±10 %, 10 % trunk payload) lifting its front-left foot, as a candump log."""
    folder = tmp_path_factory.mktemp("can")
    log = folder / "lift.log"
    assert main(["simulate-can", "--robot", "b1", "--scenario", "foot_lift", "--duration", "2.2", "--seed", "3",
                 "--out", str(log), "--no-progress"]) == 0
    return log


@pytest.fixture(scope="module")
def estimated(lift, tmp_path_factory):
    out = tmp_path_factory.mktemp("est") / "run"
    assert main(["estimate", "--log", str(lift), "--estimators", "ekf,momentum,quasi_static", "--out", str(out),
                 "--no-progress"]) == 0
    return out


def test_simulate_can_writes_the_log_its_truth_and_its_mapping(lift):
    truth = TrajectoryDataset.load(lift.with_name("lift.truth.npz"))
    assert truth.robot == "b1" and len(truth) == 2200
    meta = truth.metadata
    assert meta["simulate_can"]["scenario"] == "foot_lift" and meta["can_encoding"]["time_origin"] == 0.0
    assert meta["true_robot_spec"]["payload"]["mass"] == pytest.approx(0.1 * 55.689001, rel=1e-6)
    # the lifted foot leaves the ground for a clear interval and comes back
    state = truth.extras["contact_state"][:, 0]
    assert state[:500].all() and not state[1000:1300].any() and state[-100:].all()
    mapping = json.loads(lift.with_name("lift.mapping.json").read_text())
    assert mapping["robot"] == "b1" and len(mapping["joints"]) == 12 and mapping["imu"]["frame"] == "imu_link"
    first = lift.read_text().splitlines()[0]
    assert first.startswith("(0.0") and " can" in first  # candump: timestamp, interface, frame


def test_estimate_from_the_log_scores_every_estimator_against_mujoco(estimated):
    """The CAD model (the payload unmodelled) on the foot lift: the EKF's worst foot within 2 % of the true
    weight (measured 0.49 %), at least 2× better than the quasi-static floor (2.26 N against 10.3 N) and better
    than the momentum observer (5.27 N); contact states right on > 97 % of the steady ticks (measured
    99.97 %)."""
    for name in ("ekf", "momentum", "quasi_static"):
        assert (estimated / f"{name}.npz").is_file() and (estimated / f"{name}.csv").is_file()
    assert sorted(p.name for p in estimated.glob("forces_*.png")) == [f"forces_{f}_foot.png" for f in
                                                                     ("FL", "FR", "RL", "RR")]
    scores = {s["estimator"]: s for s in json.loads((estimated / "scores.json").read_text())}
    ekf, mo, qs = scores["ekf"], scores["momentum"], scores["quasi_static"]
    assert ekf["worst_foot_percent_weight"] < 2.0, ekf
    assert ekf["rmse_all_N"] < 0.5 * qs["rmse_all_N"] and ekf["rmse_all_N"] < mo["rmse_all_N"], scores
    assert ekf["contact_accuracy"] > 0.97
    assert "| ekf |" in (estimated / "scores.md").read_text()
    stream = json.loads((estimated / "stream.json").read_text())
    assert stream["frames"] == stream["used"] == 2200 * 15
    config = json.loads((estimated / "config.json").read_text())
    assert config["model"] == "cad" and config["ekf_settings"]["dt"] == 0.001 and config["truth_latency"] > 0


def test_the_estimate_files_hold_forces_covariances_and_states(estimated):
    record = np.load(estimated / "ekf.npz")
    n = len(record["t"])
    assert record["forces"].shape == (n, 4, 3) and record["force_cov"].shape == (n, 4, 3, 3)
    assert record["contact"].dtype == bool and not record["degraded"].any()
    assert np.all(np.linalg.eigvalsh(record["force_cov"]) > 0)
    with (estimated / "ekf.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:5] == ["t_s", "FL_foot_fx_N", "FL_foot_fy_N", "FL_foot_fz_N", "FL_foot_contact"]
    assert len(rows) == n + 1
    np.testing.assert_allclose(float(rows[500][3]), record["forces"][499, 0, 2], atol=1e-4)
    # the front-left foot is unloaded while lifted: the estimate says so
    lifted = (record["t"] > 1.05) & (record["t"] < 1.25)
    assert not record["contact"][lifted, 0].any() and np.abs(record["forces"][lifted, 0, 2]).max() < 15.0
    # its contact probability (normal force times the foot-height prior) drops, the others stay near one
    prob = record["contact_probability"]
    assert prob[lifted, 0].max() < 0.01 and prob[lifted, 1:].min() > 0.97 and prob[:400].min() > 0.97


def test_the_true_model_and_a_saved_evaluator_are_accepted(lift, tmp_path):
    """``--model true`` (the truth's rigid bodies, payload included) is within 1.5 % of the weight on every foot
    (measured 0.14 %); a saved hybrid evaluator file runs the same EKF (its figures belong to the benchmark)."""
    out = tmp_path / "true"
    assert main(["estimate", "--log", str(lift), "--model", "true", "--out", str(out), "--no-progress"]) == 0
    ekf_true = json.loads((out / "scores.json").read_text())[0]
    assert ekf_true["worst_foot_percent_weight"] < 1.5, ekf_true
    from hybrid_felan.models import HybridModel, HybridSettings
    from hybrid_felan.models.training import TrainingConfig
    from hybrid_felan.robots import RobotModel

    truth = TrajectoryDataset.load(lift.with_name("lift.truth.npz")).select(np.arange(0, 2200, 10))
    model = HybridModel(RobotModel.from_name("b1"), HybridSettings(levenberg_marquardt=False),
                        training=TrainingConfig(epochs=1, val_fraction=0.0)).fit(truth)
    path = model.export().save(tmp_path / "hybrid.npz")
    out = tmp_path / "hybrid"
    assert main(["estimate", "--log", str(lift), "--model", str(path), "--out", str(out), "--no-progress"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["model"] == str(path) and (out / "ekf.npz").is_file()


def test_a_rerun_and_bad_input_exit_2_and_touch_nothing(lift, estimated, tmp_path, capsys):
    before = {p.name: p.read_bytes() for p in estimated.iterdir()}
    log_bytes = lift.read_bytes()
    cases = [
        (["--log", str(lift), "--out", str(estimated)], "exists: choose another --out or pass --force"),
        (["--log", str(tmp_path / "missing.log"), "--out", str(tmp_path / "a")], "missing.log does not exist"),
        (["--out", str(tmp_path / "b")], "give one source: --log LOG or --interface IFACE"),
        (["--log", str(lift), "--estimators", "ekf,kalman", "--out", str(tmp_path / "c")],
         r"unknown estimators \['kalman'\]; valid estimators: ekf, momentum, quasi_static"),
        (["--log", str(lift), "--model", "nothing_here", "--out", str(tmp_path / "d")],
         "not cad, true, an evaluator file or a model folder"),
        (["--log", str(lift), "--set", "acc_nosie=1", "--out", str(tmp_path / "e")], r"unknown keys \['acc_nosie'\]"),
        (["--log", str(lift), "--tick", "-1", "--out", str(tmp_path / "f")], "--tick must be > 0"),
    ]
    for flags, message in cases:
        assert main(["estimate", *flags, "--no-progress"]) == 2, flags
        err = capsys.readouterr().err
        assert err.startswith("hybrid-felan estimate: error:") and re.search(message, err), err
    assert {p.name: p.read_bytes() for p in estimated.iterdir()} == before and lift.read_bytes() == log_bytes
    assert not any((tmp_path / x).exists() for x in "abcdef")


def test_without_its_truth_the_log_still_estimates_but_not_the_quasi_static_floor(lift, tmp_path, capsys):
    bare = tmp_path / "bare.log"
    shutil.copy(lift, bare)
    shutil.copy(lift.with_name("lift.mapping.json"), tmp_path / "bare.mapping.json")
    assert main(["estimate", "--log", str(bare), "--estimators", "quasi_static", "--out", str(tmp_path / "q"),
                 "--no-progress"]) == 2
    assert "needs the true contact set" in capsys.readouterr().err
    assert main(["estimate", "--log", str(bare), "--out", str(tmp_path / "ok"), "--no-progress"]) == 0
    assert not (tmp_path / "ok" / "scores.json").exists() and (tmp_path / "ok" / "ekf.npz").is_file()


def test_a_corrupt_log_exits_2_and_writes_no_output(lift, tmp_path, capsys):
    bad = tmp_path / "bad.log"
    lines = lift.read_text().splitlines()[:3000]
    lines[1500] = "(0.5) can0 this-is-not-a-frame"
    bad.write_text("\n".join(lines) + "\n")
    shutil.copy(lift.with_name("lift.mapping.json"), tmp_path / "bad.mapping.json")
    assert main(["estimate", "--log", str(bad), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert "unreadable" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_simulate_can_refuses_bad_requests(tmp_path, capsys):
    cases = [(["--robot", "panda", "--out", str(tmp_path / "p.log")], "needs a floating-base robot"),
             (["--scenario", "arm", "--out", str(tmp_path / "a.log")], "needs a robot with an arm"),
             (["--out", str(tmp_path / "x.csv")], "a CAN log needs one of the suffixes"),
             (["--payload-ratio", "2", "--out", str(tmp_path / "r.log")], "--payload-ratio must be in [0, 1]"),
             (["--set", "sim.motion=jump", "--out", str(tmp_path / "m.log")], "motion")]
    for flags, message in cases:
        assert main(["simulate-can", "--duration", "0.5", "--no-progress", *flags]) == 2, flags
        assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_estimate_on_live_virtual_buses(lift, tmp_path):
    """``estimate --interface virtual``: one python-can bus per mapping bus (channels renamed with --channel), a
    producer replaying the log's first 0.4 s at real-time rate; the live run writes the same kind of outputs."""
    import threading
    import time

    import can

    from hybrid_felan.estimators.canbus.logs import read_log

    mapping = json.loads(lift.with_name("lift.mapping.json").read_text())
    buses = [ch["bus"] for ch in mapping["joints"]] + [mapping["imu"]["bus"]]
    buses = list(dict.fromkeys(buses))
    frames = [m for m in read_log(lift, buses) if m.timestamp < 0.4]
    tx = {b: can.Bus(interface="virtual", channel=f"hf-cli-{b}", preserve_timestamps=True) for b in buses}

    def produce():
        time.sleep(0.5)  # the command opens its buses first
        start = time.perf_counter()
        for m in frames:
            delay = m.timestamp - (time.perf_counter() - start)
            if delay > 0:
                time.sleep(delay)
            tx[m.channel].send(m)

    producer = threading.Thread(target=produce)
    producer.start()
    out = tmp_path / "live"
    try:
        code = main(["estimate", "--interface", "virtual", *sum((["--channel", f"{b}=hf-cli-{b}"] for b in buses), []),
                     "--mapping", str(lift.with_name("lift.mapping.json")), "--duration", "0.35", "--out", str(out),
                     "--no-progress"])
    finally:
        producer.join(timeout=30)
        for bus in tx.values():
            bus.shutdown()
    assert code == 0
    record = np.load(out / "ekf.npz")
    assert 300 <= len(record["t"]) <= 351 and np.isfinite(record["forces"]).all()
    stream = json.loads((out / "stream.json").read_text())
    assert stream["used"] > 0.85 * len(frames) and stream["frames"] == stream["used"]



def test_a_held_load_is_read_by_the_wrench_state_from_the_command_line(tmp_path):
    """``simulate-can --scenario hold`` (b1_z1's gripper loaded with (0, 0, −20) N from 0.5 s) then ``estimate
    --wrench-frame ee --model true``: the end effector's force follows the load (RMSE 1.70 N over the run,
    ramp included; below 3 N) and the wrench columns are in the CSV. With the CAD model the arm's mass error
    (±10 % per link) biases the absolute force by about 5 N, while the change at the load is read right."""
    log = tmp_path / "hold.log"
    assert main(["simulate-can", "--robot", "b1_z1", "--scenario", "hold", "--duration", "1.5", "--out", str(log),
                 "--no-progress"]) == 0
    out = tmp_path / "est"
    assert main(["estimate", "--log", str(log), "--wrench-frame", "ee", "--model", "true", "--out", str(out),
                 "--no-progress"]) == 0
    ekf = json.loads((out / "scores.json").read_text())[0]
    assert ekf["wrench_force_rmse_N"] < 3.0, ekf
    record = np.load(out / "ekf.npz")
    late = record["t"] > 1.0
    np.testing.assert_allclose(record["wrench"][late, :3].mean(axis=0), [0, 0, -20], atol=2.0)
    with (out / "ekf.csv").open() as fh:
        assert next(csv.reader(fh))[-6:] == ["wrench_fx_N", "wrench_fy_N", "wrench_fz_N", "wrench_mx_Nm",
                                             "wrench_my_Nm", "wrench_mz_Nm"]
    assert main(["estimate", "--log", str(log), "--wrench-frame", "nowhere", "--out", str(tmp_path / "x"),
                 "--no-progress"]) == 2
