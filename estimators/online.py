"""The online job: state samples of a CAN stream (live or replayed) through a contact estimator, tick by tick.

:func:`run_estimator` drives any estimator with the EKF's ``step`` signature (:class:`ContactEKF`, the
momentum observer, the quasi-static inversion) over :class:`StreamSample` objects and keeps its outputs in an
:class:`EstimateRecord` (forces, covariances, contact states, filter health, degraded ticks). Ticks before every
channel has sent its first frame are skipped (counted). :func:`score` compares a record with the truth beside
the log (``encode-can`` writes it): per-foot force RMSE in N and in % of the robot's weight, and contact-state
accuracy, on the ticks where MuJoCo's contact state is steady.

Torch-free: this is the path that runs on the robot.
"""

from __future__ import annotations

import csv
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..errors import DatasetError
from ..io import atomic_file
from .canbus.assembler import StreamSample

__all__ = ["EstimateRecord", "run_estimator", "steady_mask", "truth_indices", "true_contact_set", "ForceScore",
           "score"]


@dataclass
class EstimateRecord:
    """An estimator's outputs over a run (one row per processed tick).

    Attributes
    ----------
    estimator : str
    frames : tuple of str, the contact frames (foot order)
    t : (N,) s, tick times on the frames' clock
    forces : (N, n_feet, 3) N, world frame
    contact : (N, n_feet) bool
    force_cov : (N, n_feet, 3, 3) N², or None (estimators without a covariance)
    contact_probability : (N, n_feet) or None
    nis, dof : (N,) normalised innovation squared and its degrees of freedom, or None
    degraded : (N,) bool, ticks with a stale joint or IMU channel
    skipped : int, ticks before every channel had sent its first frame
    step_time : (N,) s, wall time of each estimator step
    wrench : (N, 6) or None, the end effector's wrench ``[f N; m N·m]`` on the robot, world axes (an EKF with a
        wrench frame)
    """

    estimator: str
    frames: tuple[str, ...]
    t: np.ndarray
    forces: np.ndarray
    contact: np.ndarray
    force_cov: np.ndarray | None = None
    contact_probability: np.ndarray | None = None
    nis: np.ndarray | None = None
    dof: np.ndarray | None = None
    degraded: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    skipped: int = 0
    step_time: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wrench: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)

    def arrays(self) -> dict[str, np.ndarray]:
        """The record's arrays by name (``None`` fields left out)."""
        out = {"t": self.t, "forces": self.forces, "contact": self.contact, "degraded": self.degraded,
               "step_time": self.step_time, "frames": np.array(self.frames), "estimator": np.array(self.estimator),
               "skipped": np.array(self.skipped)}
        for name in ("force_cov", "contact_probability", "nis", "dof", "wrench"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return out

    def save_npz(self, path) -> Path:
        with atomic_file(path) as fh:
            np.savez_compressed(fh, **self.arrays())
        return Path(path)

    def save_csv(self, path) -> Path:
        """One row per tick: time, per foot ``fx fy fz`` (N), contact (0/1), and the force std (N) when known."""
        path = Path(path)
        header = ["t_s"]
        for f in self.frames:
            header += [f"{f}_fx_N", f"{f}_fy_N", f"{f}_fz_N", f"{f}_contact"]
            if self.force_cov is not None:
                header += [f"{f}_std_fx_N", f"{f}_std_fy_N", f"{f}_std_fz_N"]
        header += ["degraded"] + (["nis", "nis_dof"] if self.nis is not None else [])
        if self.wrench is not None:
            header += ["wrench_fx_N", "wrench_fy_N", "wrench_fz_N", "wrench_mx_Nm", "wrench_my_Nm", "wrench_mz_Nm"]
        with atomic_file(path, "w") as fh:
            writer = csv.writer(fh)
            writer.writerow(header)
            std = None if self.force_cov is None else np.sqrt(np.diagonal(self.force_cov, axis1=2, axis2=3))
            for i in range(len(self.t)):
                row = [f"{self.t[i]:.6f}"]
                for k in range(len(self.frames)):
                    row += [f"{x:.4f}" for x in self.forces[i, k]] + [int(self.contact[i, k])]
                    if std is not None:
                        row += [f"{x:.4f}" for x in std[i, k]]
                row.append(int(self.degraded[i]))
                if self.nis is not None:
                    row += [f"{self.nis[i]:.4f}", int(self.dof[i])]
                if self.wrench is not None:
                    row += [f"{x:.4f}" for x in self.wrench[i]]
                writer.writerow(row)
        return path


def run_estimator(samples: Iterable[StreamSample], estimator, *, name: str, frames: tuple[str, ...],
                  contact_at: Callable[[float], np.ndarray] | None = None,
                  progress: Callable[[int], None] | None = None) -> EstimateRecord:
    """Every tick of ``samples`` through ``estimator.step`` (the EKF's signature); outputs in a record.

    Parameters
    ----------
    samples : iterable of StreamSample
    estimator : ContactEKF, MomentumObserver or QuasiStaticInversion
    name : str, the estimator's name in the record
    frames : the contact frames, foot order of the estimator
    contact_at : callable, optional
        ``t -> (n_feet,) bool``, the true contact set at a tick (the quasi-static inversion needs it).
    progress : callable, optional, called with the number of processed ticks
    """
    columns = _Columns()
    skipped = 0
    clock = time.perf_counter
    for sample in samples:
        if not (np.isfinite(sample.joint_age).all() and np.isfinite(sample.imu_age).all()):
            skipped += 1  # a channel has not sent its first frame yet
            continue
        kwargs = {"joint_valid": ~sample.stale, "imu_valid": not sample.imu_stale}
        if contact_at is not None:
            kwargs["contact"] = contact_at(sample.t)
        start = clock()
        out = estimator.step(sample.t, sample.q, sample.v, sample.tau, sample.gyro, sample.acc, sample.quat, **kwargs)
        elapsed = clock() - start
        columns.append(t=sample.t, forces=out.forces, contact=out.contact, degraded=not sample.complete,
                       step_time=elapsed, force_cov=getattr(out, "force_cov", None),
                       contact_probability=getattr(out, "contact_probability", None), nis=getattr(out, "nis", None),
                       dof=getattr(out, "dof", None), wrench=getattr(out, "wrench", None))
        if progress is not None:
            progress(columns.n)
    if columns.n == 0:
        raise DatasetError("the stream gave no complete sample: no estimate (is every joint and the IMU on the bus?)")
    c = columns.arrays()
    return EstimateRecord(
        estimator=name, frames=tuple(frames), t=c["t"], forces=c["forces"], contact=c["contact"].astype(bool),
        force_cov=c.get("force_cov"), contact_probability=c.get("contact_probability"), nis=c.get("nis"),
        dof=None if "dof" not in c else c["dof"].astype(int), degraded=c["degraded"].astype(bool), skipped=skipped,
        step_time=c["step_time"], wrench=c.get("wrench"))


class _Columns:
    """Per-tick outputs in preallocated arrays that double when full: no Python object per tick is kept (a
    long run would otherwise fill the heap, and the garbage collector's passes over it land in the ticks)."""

    def __init__(self, capacity: int = 4096):
        self.n, self._capacity, self._arrays = 0, capacity, {}

    def append(self, **values) -> None:
        if self.n == 0:
            self._arrays = {k: np.zeros((self._capacity, *np.shape(v))) for k, v in values.items() if v is not None}
        elif self.n == self._capacity:
            self._capacity *= 2
            for k, a in self._arrays.items():
                grown = np.zeros((self._capacity, *a.shape[1:]))
                grown[:self.n] = a
                self._arrays[k] = grown
        for k, a in self._arrays.items():
            a[self.n] = values[k]
        self.n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: a[:self.n].copy() for k, a in self._arrays.items()}


# ---------------------------------------------------------------------------------------------- scoring
def steady_mask(contact_state: np.ndarray, half: int = 2) -> np.ndarray:
    """(N, n_feet) samples whose foot keeps its contact state over ±``half`` samples.

    MuJoCo's soft contacts chatter (a stance foot's force drops to zero for single ticks); no filter sees a
    1-ms impulse, so scores skip those ticks.
    """
    contact_state = np.asarray(contact_state, dtype=bool)
    n = len(contact_state)
    out = np.zeros_like(contact_state)
    if n <= 2 * half:
        return out
    ref = contact_state[half:n - half]
    ok = np.ones_like(ref)
    for d in range(-half, half + 1):
        ok &= contact_state[half + d:n - half + d] == ref
    out[half:n - half] = ok
    return out


def truth_indices(t: np.ndarray, truth_t: np.ndarray, origin: float) -> np.ndarray:
    """Index of the truth sample of each tick time ``t`` (frame clock; the truth's time ``origin`` on that clock),
    -1 where no truth sample is within half a period."""
    truth_t = np.asarray(truth_t, dtype=float)
    if len(truth_t) < 2:
        raise DatasetError("the truth needs at least 2 samples")
    dt = float(np.median(np.diff(truth_t)))
    idx = np.rint((np.asarray(t) - origin - truth_t[0]) / dt).astype(int)
    ok = (idx >= 0) & (idx < len(truth_t))
    idx = np.where(ok, idx, 0)
    ok &= np.abs(truth_t[idx] + origin - t) <= 0.5 * dt
    return np.where(ok, idx, -1)


def true_contact_set(truth, *, origin: float = 0.0, latency: float = 0.0) -> Callable[[float], np.ndarray]:
    """``t -> (n_feet,) bool``: the truth's contact state at the tick time ``t`` (frame clock; tick ``k`` at
    ``origin + t_k + latency``), the quasi-static inversion's contact set."""
    state = np.asarray(truth.extras["contact_state"], dtype=bool)

    def contact_at(t: float) -> np.ndarray:
        return state[max(int(truth_indices(np.array([t - latency]), truth.t, origin)[0]), 0)]

    return contact_at


@dataclass(frozen=True)
class ForceScore:
    """Per-foot force RMSE (N; all three axes) and contact accuracy of one estimator against the truth.

    ``rmse[k]`` is over the steady ticks of foot ``k`` after the warm-up; ``rmse_all`` over every foot and
    axis; ``percent_weight`` divides by the robot's weight ``m·g``.
    """

    estimator: str
    frames: tuple[str, ...]
    rmse: tuple[float, ...]
    rmse_all: float
    weight: float
    contact_accuracy: float
    ticks: int
    wrench_force_rmse: float | None = None

    @property
    def percent_weight(self) -> tuple[float, ...]:
        return tuple(100.0 * r / self.weight for r in self.rmse)

    @property
    def worst_percent(self) -> float:
        return max(self.percent_weight)

    def to_dict(self) -> dict:
        return {"estimator": self.estimator, "frames": list(self.frames), "rmse_N": list(self.rmse),
                "rmse_percent_weight": list(self.percent_weight), "rmse_all_N": self.rmse_all,
                "worst_foot_percent_weight": self.worst_percent, "weight_N": self.weight,
                "contact_accuracy": self.contact_accuracy, "ticks": self.ticks,
                "wrench_force_rmse_N": self.wrench_force_rmse}


def score(record: EstimateRecord, truth, *, weight: float, origin: float = 0.0, warmup: float = 0.05) -> ForceScore:
    """Score a record against a truth data set (``contact_forces`` per frame, ``extras["contact_state"]``).

    Parameters
    ----------
    record : EstimateRecord
    truth : TrajectoryDataset
    weight : float, N, the robot's weight (the RMSE's unit of comparison)
    origin : float, s, the frame-clock time of the truth's time 0 (``encode-can``'s ``start_time``)
    warmup : float, s, ticks this close to the first tick are left out (the filter converging)
    """
    missing = [f for f in record.frames if f not in truth.contact_forces]
    if missing or "contact_state" not in truth.extras:
        raise DatasetError(f"the truth has no contact forces / states for {missing or 'the feet'}: nothing to score")
    idx = truth_indices(record.t, truth.t, origin)
    use = (idx >= 0) & (record.t >= record.t[0] + warmup)
    if not use.any():
        raise DatasetError("no tick of the estimate falls on a truth sample: do the log and the truth belong together?")
    state = np.asarray(truth.extras["contact_state"], dtype=bool)
    steady = steady_mask(state)[idx[use]]
    forces = np.stack([truth.contact_forces[f] for f in record.frames], 1)[idx[use]]
    err = record.forces[use] - forces
    rmse = tuple(float(np.sqrt(np.mean(err[steady[:, k], k] ** 2))) if steady[:, k].any() else float("nan")
                 for k in range(len(record.frames)))
    rmse_all = float(np.sqrt(np.mean(err[steady] ** 2)))
    accuracy = float(np.mean(record.contact[use][steady] == state[idx[use]][steady]))
    wrench = None
    if record.wrench is not None and "hand_force" in truth.extras:  # the end effector's force against the load
        wrench = float(np.sqrt(np.mean((record.wrench[use, :3] - truth.extras["hand_force"][idx[use]]) ** 2)))
    return ForceScore(record.estimator, record.frames, rmse, rmse_all, float(weight), accuracy, int(use.sum()),
                      wrench)

