"""What every benchmark records beside its figures: the machine, the versions, the load."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import subprocess
import time
from pathlib import Path

__all__ = ["machine_notes", "commit", "write_results", "save_results", "RESULTS_DIR", "time_block", "merge_rows"]

RESULTS_DIR = Path(__file__).resolve().parent / "results"

_PACKAGES = ("numpy", "scipy", "pin", "proxsuite", "torch", "mujoco", "coal")


def machine_notes(packages: tuple[str, ...] = _PACKAGES) -> dict:
    """Platform, CPU count, torch threads (if torch is loaded), load average and package versions."""
    versions = {}
    for pkg in packages:
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    notes = {
        "platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(), "load_average_1_5_15min": load,
        "note": "shared 2-core machine: compare figures within one run (side by side), not across runs",
        "versions": versions,
    }
    import sys

    if "torch" in sys.modules:
        notes["torch_threads"] = sys.modules["torch"].get_num_threads()
    return notes


def commit() -> str | None:
    """The git commit of the code that runs (None outside a checkout): results name the code that made them."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return (out.stdout.strip() or None) if out.returncode == 0 else None


def write_results(path: Path, payload: dict) -> Path:
    """Write the results JSON atomically (temporary file, fsync, rename)."""
    from hybrid_felan.io import atomic_write_text

    return atomic_write_text(Path(path), json.dumps(payload, indent=2, default=float))


def save_results(name: str, payload: dict, *, quick: bool, output: Path | None = None) -> Path:
    """Write ``payload`` to ``output`` (default ``results/<name>.json``, ``<name>_quick.json`` for a quick run),
    say where, and return the path."""
    path = Path(output) if output is not None else RESULTS_DIR / f"{name}{'_quick' if quick else ''}.json"
    write_results(path, payload)
    print(f"wrote {path}")
    return path


def merge_rows(path: Path, rows: dict, order, rows_of, matches) -> dict:
    """``rows`` (one run of a subset of a benchmark's rows) merged into the rows of the full results at ``path``, in
    ``order``; each kept row carries the commit of the run that made it. ``rows_of(results)``: the rows of a results
    dict; ``matches(results)``: the old results were made on the same data (else ``rows`` alone). The file is only
    read."""
    try:
        old = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return rows
    if old.get("quick") or not matches(old):
        return rows
    merged = {name: {"commit": old.get("commit"), **r} for name, r in rows_of(old).items()}
    merged.update(rows)
    return {name: merged[name] for name in order if name in merged}


def time_block(fn, samples, calls: int) -> tuple[float, float]:
    """Mean wall-clock and process-CPU seconds per call over ``calls`` calls of ``fn(*sample)`` cycling through
    ``samples`` (the CPU time is less sensitive to the other processes of a shared machine)."""
    n = len(samples)
    c0, t0 = time.process_time(), time.perf_counter()
    for i in range(calls):
        fn(*samples[i % n])
    return (time.perf_counter() - t0) / calls, (time.process_time() - c0) / calls
