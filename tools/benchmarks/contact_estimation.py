"""Online contact estimation from CAN logs: accuracy against MuJoCo's foot forces, and speed, side by side.

Every figure comes from CAN logs on disk (candump ``.log``), never from simulator states: each scenario is
simulated in MuJoCo (``simulate-can``'s function: a true robot = CAD perturbed by ±10 % and an unmodelled trunk
payload of 10 % of its weight), encoded as the CAN traffic the robot would send (the DBC's fixed point, the
mapping's gears, IMU noise and bias, per-bus timing and jitter: the default :class:`CanEncodingSettings`),
written, read back with python-can, assembled tick by tick and estimated.

Accuracy. Scenarios of ``b1``: standing, shifting its weight, lifting one foot and putting it back, pushed on
the base; of ``b1_z1``: standing while its arm moves, and holding a 2-kg load at the gripper (``(0, 0, −20)`` N from
0.5 s; the EKF then has a wrench state at the end effector, scored against the load). Models: ``true`` (the true robot's rigid bodies: the
model is right), ``cad`` (the unmodelled payload) and, on ``b1``, ``hybrid`` (a hybrid model trained on a
separate excitation run of the same true robot, exported to its NumPy evaluator). Estimators: the EKF, the
generalised-momentum observer (the baseline) and the quasi-static inversion (gravity only, the true contact
set: the floor). Metric: per-foot RMSE of the world force over its three axes, on the ticks whose true contact
state is steady (±2 ticks: MuJoCo's soft contacts chatter), after a 50 ms warm-up, in % of the true robot's
weight (payload included); the worst foot of each run is the figure; contact-state accuracy on the same ticks.

Targets (issue 9): worst-foot RMSE ≤ 1.5 % with the true model, ≤ 2 % with the CAD model, ≤ 1 % with the
hybrid; the EKF at least 2× better than the quasi-static inversion and at most 0.8× the momentum observer's
RMSE; contact accuracy > 97 %.

Speed (one process, side by side; each figure the median of 3 runs, the best beside it): the median EKF step
on ``b1_z1`` and ``b1`` (CAD model; the hybrid evaluator on ``b1`` for the record); reading, decoding and
assembling a 60 s log of ``b1`` (4 buses + IMU) as a real-time factor (python-can's reader alone, decode +
assembly of the frames in memory, both); the whole pipeline (decode, assemble, EKF at 1 kHz) as a real-time
factor, from frames in memory and from the log file. Targets: EKF ≤ 250 µs on b1_z1; decode + assembly ≥ 20×
real time; pipeline ≥ 2× real time.

Run: ``python tools/benchmarks/contact_estimation.py [--quick] [--output PATH]`` (OPENBLAS_NUM_THREADS=1 is set
here: the filter's matrices are small).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hybrid_felan.estimators.canbus import default_mapping  # noqa: E402
from hybrid_felan.estimators.canbus.assembler import StreamAssembler, StreamLimits  # noqa: E402
from hybrid_felan.estimators.canbus.codec import CanCodec  # noqa: E402
from hybrid_felan.estimators.canbus.encoder import CanEncodingSettings, encode_dataset, write_truth  # noqa: E402
from hybrid_felan.estimators.canbus.logs import read_log, replay, write_log  # noqa: E402
from hybrid_felan.estimators.ekf import ContactEKFSettings  # noqa: E402
from hybrid_felan.estimators.online import run_estimator, score, true_contact_set  # noqa: E402
from hybrid_felan.robots import RobotModel  # noqa: E402
from hybrid_felan.tools.benchmarks._common import commit, machine_notes, save_results  # noqa: E402
from hybrid_felan.tools.commands.estimate import build_estimator, true_weight, truth_origin  # noqa: E402
from hybrid_felan.tools.commands.simulate_can import simulate_can  # noqa: E402

TARGETS = {"true_percent": 1.5, "cad_percent": 2.0, "hybrid_percent": 1.0, "vs_quasi_static": 0.5,
           "vs_momentum": 0.8, "contact_accuracy": 0.97, "ekf_step_us_b1_z1": 250.0, "decode_realtime": 20.0,
           "pipeline_realtime": 2.0}
ROBOT_SEED = 0  # one true robot per catalogue robot: every scenario and the hybrid's training data
SCENARIOS = (("b1", "stand", 1), ("b1", "weight_shift", 2), ("b1", "foot_lift", 3), ("b1", "push", 4),
             ("b1_z1", "arm", 5), ("b1_z1", "hold", 6))
WRENCH_SCENARIOS = ("hold",)  # the EKF gets a wrench state at the end effector
HYBRID_TRAINING = {"scenario": "excite", "seed": 11, "duration": 6.0, "epochs": 30}
EKF_SETTINGS = {"stance_velocity_noise": 0.03}


def _simulate(robot: str, scenario: str, seed: int, duration: float):
    data, true = simulate_can(robot, scenario, duration=duration, seed=seed, robot_seed=ROBOT_SEED, perturb=0.1,
                              payload_ratio=0.1, payload_com=(0.05, 0.02, 0.04))
    return data, true


def _write_log(folder: Path, name: str, data, robot: RobotModel, seed: int):
    mapping = default_mapping(robot)
    codec = CanCodec(mapping, robot)
    settings = CanEncodingSettings(seed=seed)
    log = folder / f"{name}.log"
    write_log(log, encode_dataset(data, codec, settings, robot=robot), mapping.buses)
    truth_path, _ = write_truth(log, data, settings, mapping)
    return log, mapping, codec


def _samples(log: Path, mapping, codec, start: float):
    assembler = StreamAssembler(codec, limits=StreamLimits())
    return replay(read_log(log, mapping.buses), assembler, tick=0.001, start=start)


def _estimate(name, dynamics, robot, log, mapping, codec, truth, settings, wrench_frame=None):
    origin, latency = truth_origin(truth, mapping)
    start = origin + float(truth.t[0]) + latency
    estimator = build_estimator(name, dynamics, robot, mapping.imu.frame, settings, wrench_frame=wrench_frame)
    contact_at = true_contact_set(truth, origin=origin, latency=latency) if name == "quasi_static" else None
    record = run_estimator(_samples(log, mapping, codec, start), estimator, name=name,
                           frames=tuple(robot.contact_frames), contact_at=contact_at)
    record.t = record.t - latency
    return record, score(record, truth, weight=true_weight(truth, robot), origin=origin)


def _train_hybrid(true, folder: Path, quick: bool):
    from hybrid_felan.models import HybridModel, HybridSettings
    from hybrid_felan.models.training import TrainingConfig

    cfg = HYBRID_TRAINING
    data, _ = _simulate("b1", cfg["scenario"], cfg["seed"], 2.0 if quick else cfg["duration"])
    cad = RobotModel.from_name("b1")
    t0 = time.perf_counter()
    model = HybridModel(cad, HybridSettings(), training=TrainingConfig(epochs=3 if quick else cfg["epochs"])).fit(data)
    seconds = time.perf_counter() - t0
    evaluator = model.export()
    path = evaluator.save(folder / "hybrid_b1.npz")
    from hybrid_felan.models.export import load_evaluator
    masses = {k: float(v.mass) for k, v in evaluator.chain_inertia(cad.neutral()).items()}
    return load_evaluator(path), {"train_seconds": seconds, "chain_masses_kg": masses,
                                  "total_mass_kg": sum(masses.values()), "true_total_mass_kg": true.robot.total_mass,
                                  "cad_total_mass_kg": cad.total_mass}


def accuracy(folder: Path, quick: bool) -> tuple[list[dict], dict]:
    settings = ContactEKFSettings(dt=0.001, **EKF_SETTINGS)
    rows, hybrid_info, hybrid = [], None, None
    scenarios = SCENARIOS[:1] if quick else SCENARIOS
    for robot_name, scenario, seed in scenarios:
        duration = 1.0 if quick else 4.0
        data, true = _simulate(robot_name, scenario, seed, duration)
        robot = RobotModel.from_name(robot_name)
        log, mapping, codec = _write_log(folder, f"{robot_name}_{scenario}", data, robot, seed)
        from hybrid_felan.data import TrajectoryDataset
        truth = TrajectoryDataset.load(log.with_name(log.stem + ".truth.npz"))
        models = {"true": true.robot, "cad": robot}
        if robot_name == "b1":
            if hybrid is None:
                hybrid, hybrid_info = _train_hybrid(true, folder, quick)
            models["hybrid"] = hybrid
        estimators = ("ekf",) if quick else ("ekf", "momentum", "quasi_static")
        for model_name, dynamics in models.items():
            for est in estimators:
                wrench = robot.end_effector if scenario in WRENCH_SCENARIOS else None
                record, s = _estimate(est, dynamics, robot, log, mapping, codec, truth, settings, wrench)
                rows.append({"robot": robot_name, "scenario": scenario, "seed": seed, "model": model_name,
                             "estimator": est, "worst_foot_percent": s.worst_percent,
                             "per_foot_percent": list(s.percent_weight), "rmse_all_N": s.rmse_all,
                             "contact_accuracy": s.contact_accuracy, "ticks": s.ticks,
                             "median_step_us": 1e6 * float(np.median(record.step_time)),
                             "wrench_force_rmse_N": s.wrench_force_rmse})
                print(f"{robot_name:6s} {scenario:12s} {model_name:6s} {est:12s} worst foot "
                      f"{s.worst_percent:5.2f} % of weight, all {s.rmse_all:6.2f} N, contact "
                      f"{100 * s.contact_accuracy:6.2f} %, step {rows[-1]['median_step_us']:5.0f} µs", flush=True)
    return rows, hybrid_info or {}


def _stand_log(folder: Path, robot_name: str, duration: float):
    data, _ = _simulate(robot_name, "stand", 21, duration)
    robot = RobotModel.from_name(robot_name)
    log, mapping, codec = _write_log(folder, f"{robot_name}_speed", data, robot, 21)
    return log, mapping, codec, robot, data


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(median, best) wall seconds of ``fn()`` over ``repeats`` runs."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(min(times))


def _ekf_run(messages, mapping, codec, robot, dynamics, settings):
    return run_estimator(replay(messages, StreamAssembler(codec), tick=0.001),
                         build_estimator("ekf", dynamics, robot, mapping.imu.frame, settings), name="ekf",
                         frames=tuple(robot.contact_frames))


def speed(folder: Path, quick: bool, hybrid) -> dict:
    """Real-time factors (log seconds / wall seconds; median and best of 3 runs) and EKF step times."""
    repeats = 3
    duration = 5.0 if quick else 60.0
    log, mapping, codec, robot, _ = _stand_log(folder, "b1", duration)
    messages = list(read_log(log, mapping.buses))
    out = {"log_seconds": duration, "frames": len(messages), "repeats": repeats}

    def realtime(key, fn, seconds=duration):
        median, best = _timed(fn, repeats)
        out[f"{key}_realtime"], out[f"{key}_realtime_best"] = seconds / median, seconds / best

    realtime("read", lambda: sum(1 for _ in read_log(log, mapping.buses)))
    realtime("decode_assemble", lambda: sum(1 for _ in replay(messages, StreamAssembler(codec), tick=0.001)))
    realtime("read_decode_assemble",
             lambda: sum(1 for _ in replay(read_log(log, mapping.buses), StreamAssembler(codec), tick=0.001)))
    out["decode_assemble_us_per_frame"] = 1e6 * duration / out["decode_assemble_realtime"] / len(messages)
    settings = ContactEKFSettings(dt=0.001, **EKF_SETTINGS)
    # the pipeline: decode, assemble and the EKF at every tick (b1, CAD model), from frames in memory and from
    # the log file (python-can's reader included)
    records = []
    realtime("pipeline_b1", lambda: records.append(_ekf_run(messages, mapping, codec, robot, robot, settings)))
    realtime("pipeline_from_file_b1",
             lambda: _ekf_run(read_log(log, mapping.buses), mapping, codec, robot, robot, settings))
    out["ekf_step_us_b1"] = 1e6 * float(np.median(np.concatenate([r.step_time for r in records])))
    if hybrid is not None:
        part = [m for m in messages if m.timestamp < messages[0].timestamp + min(duration, 10.0)]
        rec_h = _ekf_run(part, mapping, codec, robot, hybrid, settings)
        out["ekf_step_us_b1_hybrid"] = 1e6 * float(np.median(rec_h.step_time))
    # b1_z1: the EKF step and the pipeline (24 DOF, 4 feet, 5 buses + IMU)
    z_duration = 2.0 if quick else 10.0
    log_z, mapping_z, codec_z, robot_z, _ = _stand_log(folder, "b1_z1", z_duration)
    messages_z = list(read_log(log_z, mapping_z.buses))
    records = []
    realtime("pipeline_b1_z1", lambda: records.append(
        _ekf_run(messages_z, mapping_z, codec_z, robot_z, robot_z, settings)), z_duration)
    steps = np.concatenate([r.step_time for r in records])
    out["ekf_step_us_b1_z1"] = 1e6 * float(np.median(steps))
    out["ekf_step_us_b1_z1_per_run"] = [1e6 * float(np.median(r.step_time)) for r in records]
    out["ekf_step_us_b1_z1_p90"] = 1e6 * float(np.percentile(steps, 90))
    return out


def verdicts(rows: list[dict], timing: dict) -> dict:
    ekf = [r for r in rows if r["estimator"] == "ekf"]

    def worst(model):
        vals = [r["worst_foot_percent"] for r in ekf if r["model"] == model and r["robot"] == "b1"]
        vals += [r["worst_foot_percent"] for r in ekf if r["model"] == model and r["robot"] != "b1"
                 and model != "hybrid"]
        return max(vals) if vals else None

    def ratio(other):
        out = []
        for r in ekf:
            o = [x for x in rows if x["estimator"] == other and x["model"] == r["model"]
                 and x["scenario"] == r["scenario"] and x["robot"] == r["robot"]]
            if o:
                out.append(r["rmse_all_N"] / o[0]["rmse_all_N"])
        return max(out) if out else None

    v = {"true_worst_percent": worst("true"), "cad_worst_percent": worst("cad"),
         "hybrid_worst_percent": worst("hybrid"), "worst_ratio_vs_quasi_static": ratio("quasi_static"),
         "worst_ratio_vs_momentum": ratio("momentum"),
         "min_contact_accuracy": min(r["contact_accuracy"] for r in ekf),
         "held_load_force_rmse_N": {r["model"]: r["wrench_force_rmse_N"] for r in ekf
                                    if r["wrench_force_rmse_N"] is not None}}
    checks = {
        "true_percent": v["true_worst_percent"] is not None and v["true_worst_percent"] <= TARGETS["true_percent"],
        "cad_percent": v["cad_worst_percent"] is not None and v["cad_worst_percent"] <= TARGETS["cad_percent"],
        "hybrid_percent": v["hybrid_worst_percent"] is not None
        and v["hybrid_worst_percent"] <= TARGETS["hybrid_percent"],
        "vs_quasi_static": v["worst_ratio_vs_quasi_static"] is not None
        and v["worst_ratio_vs_quasi_static"] <= TARGETS["vs_quasi_static"],
        "vs_momentum": v["worst_ratio_vs_momentum"] is not None
        and v["worst_ratio_vs_momentum"] <= TARGETS["vs_momentum"],
        "contact_accuracy": v["min_contact_accuracy"] > TARGETS["contact_accuracy"],
        "ekf_step_us_b1_z1": timing["ekf_step_us_b1_z1"] <= TARGETS["ekf_step_us_b1_z1"],
        "decode_realtime": timing["decode_assemble_realtime"] >= TARGETS["decode_realtime"],
        "pipeline_realtime": min(timing["pipeline_b1_realtime"], timing["pipeline_b1_z1_realtime"])
        >= TARGETS["pipeline_realtime"],
    }
    return {"figures": v, "met": checks}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one short scenario, the EKF only (a smoke run)")
    parser.add_argument("--output", type=Path, help="results JSON (default tools/benchmarks/results/...)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        rows, hybrid_info = accuracy(folder, args.quick)
        hybrid = None
        if hybrid_info:
            from hybrid_felan.models.export import load_evaluator
            hybrid = load_evaluator(folder / "hybrid_b1.npz")
        timing = speed(folder, args.quick, hybrid)
    result = verdicts(rows, timing)
    print("\nspeed:")
    for key, value in timing.items():
        print(f"  {key}: {value:.1f}" if isinstance(value, float) else f"  {key}: {value}")
    print("\ntargets:")
    for key, ok in result["met"].items():
        print(f"  {key}: {'met' if ok else 'NOT MET'} (target {TARGETS[key]})")
    print("figures:", {k: (round(x, 3) if isinstance(x, float) else x) for k, x in result["figures"].items()})
    payload = {"quick": args.quick, "commit": commit(), "machine": machine_notes(),
               "config": {"scenarios": SCENARIOS[:1] if args.quick else SCENARIOS, "robot_seed": ROBOT_SEED,
                          "payload_ratio": 0.1, "perturb": 0.1, "ekf_settings": EKF_SETTINGS,
                          "encoding": CanEncodingSettings().to_dict(), "hybrid_training": HYBRID_TRAINING,
                          "targets": TARGETS},
               "accuracy": rows, "hybrid": hybrid_info, "speed": timing, **result}
    save_results("contact_estimation", payload, quick=args.quick, output=args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
