"""DeLaN on the DeLaN reference's own 2-DOF character data: test torque MSE and wall time vs the reference.

The reference implementation (Lutter et al.) trains 10,000 epochs (about 11-15 min on these machines) and
reports a test torque MSE of 4.3e-4 on the characters ``e``, ``q``, ``v``. Here the project's DeLaN
(``hybrid_felan.models.delan.DeLaN``, trained by ``hybrid_felan.models.training.train``) is trained on the
other 17 characters, of which 3 (drawn with the seed) are held out for validation: early stopping and the
restored weights use the validation loss only; the test characters are touched once, at the end.
Target: below 4.3e-4 in at most a fifth of the reference's time (<= ~2.5 min).

``--tune`` runs a small grid (Adam learning rate, batch size, width, dtype) at a shorter budget and ranks it
by validation loss (written to ``results/delan_character_tune.json``). The default settings below come from
exploratory runs (Adam 3e-3 vs 1e-2, batch 128 vs 256, float64 vs float32; float32 and 1e-2 diverged) and
from the first two grid points (300 epochs, batch 128: validation loss 7.3e-3 at lr 1e-3, 3.2e-3 at 3e-3);
the full grid did not fit in the time available on the shared machine.

Run: ``python tools/benchmarks/delan_character.py [--quick] [--tune] [--data PATH]``; writes
``tools/benchmarks/results/delan_character.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hybrid_felan.tools.benchmarks._common import machine_notes  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "delan_character.json"
TUNE_RESULTS = HERE / "results" / "delan_character_tune.json"
DEFAULT_DATA = HERE.parents[2] / "shared" / "data" / "delan_character"
REFERENCE_TEST_MSE = 4.3e-4
REFERENCE_MINUTES = (11.0, 15.0)
TEST_CHARACTERS = ("e", "q", "v")

#: see the module docstring for how these were chosen
DEFAULT = {"width": 64, "depth": 2, "activation": "softplus", "diag_eps": 1e-3, "lr": 3e-3, "batch_size": 128,
           "epochs": 1000, "lr_schedule": "cosine", "lr_min_ratio": 0.01, "dtype": "float64", "weight_decay": 0.0,
           "max_seconds": 150.0, "patience": None}


def load_data(path: Path):
    """The character data as a TrajectoryDataset (the project's loader when present)."""
    try:
        from hybrid_felan.data.loaders import load_delan_character
    except ImportError:
        load_delan_character = None
    if load_delan_character is not None:
        return load_delan_character(path)
    from hybrid_felan.data import TrajectoryDataset

    path = path / "character_data.npz" if path.is_dir() else path
    with np.load(path, allow_pickle=False) as d:
        return TrajectoryDataset(
            t=d["t"], q=d["qp"], v=d["qv"], a=d["qa"], tau=d["tau"], robot="delan_2dof",
            trajectory=d["trajectory_index"].astype(np.int64),
            extras={"inertial": d["m"], "coriolis": d["c"], "gravity": d["g"], "friction": np.zeros_like(d["tau"])},
            metadata={"labels": [str(x) for x in d["labels"]]},
        )


def split(dataset):
    labels = list(dataset.metadata["labels"])
    test_ids = [labels.index(c) for c in TEST_CHARACTERS]
    train, test = dataset.split_by_trajectory(test_ids)
    return train, test, labels


class OwnDeLaN:
    """Fallback when the project's DeLaN is unavailable: the DeLaN network of ``delan_training_step.py``
    (hand-written JVP), trained by the same ``train`` loop, answering ``fit`` / ``decompose``."""

    def __init__(self, n_dof, *, width, depth, diag_eps, seed, training):
        sys.path.insert(0, str(HERE))
        from delan_training_step import DelanNet

        self.net = DelanNet(n_dof, width, depth, eps=diag_eps, seed=seed).double()
        self.training = training

    def _terms(self, q, v, a):
        H, Hdot_qd, dT, dV = self.net.terms_jvp(q, v, separate=True)
        return (H @ a[..., None])[..., 0], Hdot_qd - dT, dV

    def fit(self, data):
        from hybrid_felan.models.training import dataset_tensors, train

        def loss_fn(module, batch):
            inertial, coriolis, gravity = self._terms(batch["q"], batch["v"], batch["a"])
            loss = ((inertial + coriolis + gravity - batch["tau"]) ** 2).mean()
            return loss, {"torque": float(loss.detach())}

        self.history_ = train(self.net, loss_fn, dataset_tensors(data), None, self.training)
        self.net.double()
        return self

    def decompose(self, q, v, a):
        from hybrid_felan.models import TorqueDecomposition

        t = [torch.as_tensor(np.asarray(x), dtype=torch.float64) for x in (q, v, a)]
        inertial, coriolis, gravity = (x.detach().numpy() for x in self._terms(*t))
        return TorqueDecomposition(inertial, coriolis, gravity, np.zeros_like(inertial))


def project_delan():
    """The project's DeLaN class, or (None, reason)."""
    try:
        from hybrid_felan.models.delan import DeLaN, DeLaNNetwork
    except ImportError as err:
        return None, f"hybrid_felan.models.delan not importable: {err}"
    x = torch.zeros(2, 2, dtype=torch.float64)
    try:
        DeLaNNetwork(2).loss({"q": x, "v": x, "a": x, "tau": x})
    except Exception as err:  # noqa: BLE001 - report why and fall back
        return None, f"hybrid_felan.models.delan.DeLaNNetwork failed: {type(err).__name__}: {err}"
    return DeLaN, None


def make_model(settings: dict, seed: int, n_dof: int = 2):
    from hybrid_felan.models.training import TrainingConfig

    s = settings
    training = TrainingConfig(
        epochs=s["epochs"], batch_size=s["batch_size"], lr=s["lr"], weight_decay=s["weight_decay"],
        lr_schedule=s["lr_schedule"], lr_min=s["lr"] * s["lr_min_ratio"], patience=s["patience"],
        val_fraction=0.18, seed=seed, max_seconds=s["max_seconds"], dtype=s["dtype"], progress=s.get("progress", False),
    )
    delan, _ = project_delan()
    if delan is None:
        return OwnDeLaN(n_dof, width=s["width"], depth=s["depth"], diag_eps=s["diag_eps"], seed=seed,
                        training=training)
    from hybrid_felan.models.delan import DeLaNSettings

    settings = DeLaNSettings(n_dof=n_dof, width=s["width"], depth=s["depth"], activation=s["activation"],
                             diag_eps=s["diag_eps"], seed=seed)
    return delan(None, settings, training=training)


def fit_and_score(settings: dict, train, test, seed: int) -> dict:
    from hybrid_felan.models.metrics import decomposition_errors, nmse_per_joint, torque_mse, truth_decomposition

    model = make_model(settings, seed)
    t0 = time.perf_counter()
    model.fit(train)
    wall = time.perf_counter() - t0
    h = model.history_
    val_chars = None
    out = {"settings": settings, "wall_time_s": wall, "epochs_run": h.epochs_run, "best_epoch": h.best_epoch,
           "stopped_reason": h.stopped_reason, "best_val_loss": h.best_val_loss,
           "val_loss_curve_every_50": list(h.val_loss[::50]) if h.val_loss else None, "val_characters": val_chars}
    if test is not None:
        dec = model.decompose(test.q, test.v, test.a)
        out.update({
            "test_torque_mse": torque_mse(test.tau, dec.total),
            "test_torque_mse_per_joint": torque_mse(test.tau, dec.total, per_joint=True).tolist(),
            "test_nmse_per_joint": nmse_per_joint(test.tau, dec.total).tolist(),
            "test_decomposition": decomposition_errors(dec, truth_decomposition(test)),
        })
    return out


def tune(train, seed: int, quick: bool) -> dict:
    """A small grid ranked by validation loss (the test characters are not used)."""
    grid = [dict(DEFAULT, lr=lr, batch_size=bs, width=w, dtype=dt, epochs=30 if quick else 300, max_seconds=None)
            for lr, bs, w, dt in ([(3e-3, 128, 64, "float64"), (1e-3, 512, 64, "float64")] if quick else
                                  [(1e-3, 128, 64, "float64"), (3e-3, 128, 64, "float64"), (1e-2, 128, 64, "float64"),
                                   (3e-3, 512, 64, "float64"), (3e-3, 128, 32, "float64"), (3e-3, 128, 128, "float64"),
                                   (3e-3, 128, 64, "float32")])]
    rows = []
    for s in grid:
        r = fit_and_score(s, train, None, seed)
        rows.append(r)
        print(f"  tune lr={s['lr']:.0e} batch={s['batch_size']} width={s['width']} {s['dtype']}: "
              f"val {r['best_val_loss']:.3e} ({r['wall_time_s']:.1f} s)", flush=True)
    best = min(rows, key=lambda r: r["best_val_loss"])
    return {"rows": rows, "best": best["settings"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small version (< 1 min) for the smoke test")
    parser.add_argument("--tune", action="store_true", help="rank a small grid by validation loss first")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--progress", action="store_true")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    dataset = load_data(args.data)
    train, test, labels = split(dataset)
    settings = dict(DEFAULT, progress=args.progress)
    if args.quick:
        settings.update(epochs=20, max_seconds=30.0)
    tuned = None
    if args.tune:
        print("tuning on the validation characters:")
        tuned = tune(train, args.seed, args.quick)
        (TUNE_RESULTS if not args.quick else args.output.with_name("delan_character_tune_quick.json")).write_text(
            json.dumps({"benchmark": "delan_character_tune", "quick": args.quick, "seed": args.seed, **tuned,
                        "machine": machine_notes()}, indent=2))
        settings.update({k: tuned["best"][k] for k in ("lr", "batch_size", "width", "dtype")})
    why = project_delan()[1]
    if why is not None:
        print(f"NOTE: the project's DeLaN is unavailable ({why}); using the benchmark's own DeLaN network")
    print(f"DeLaN on {len(train)} training samples (17 characters, 3 of them validation), "
          f"test {', '.join(TEST_CHARACTERS)} ({len(test)} samples); settings {settings}")
    result = fit_and_score(settings, train, test, args.seed)
    minutes = result["wall_time_s"] / 60
    budget = REFERENCE_MINUTES[0] / 5
    print(f"test torque MSE {result['test_torque_mse']:.3e} (reference DeLaN 4.3e-4 after 10,000 epochs, "
          f"{REFERENCE_MINUTES[0]:.0f}-{REFERENCE_MINUTES[1]:.0f} min)")
    print(f"training wall time {result['wall_time_s']:.1f} s = {minutes:.2f} min over {result['epochs_run']} epochs "
          f"(target <= {budget:.1f}-{REFERENCE_MINUTES[1] / 5:.1f} min); best epoch {result['best_epoch']}, "
          f"stopped: {result['stopped_reason']}")
    for term, e in result["test_decomposition"].items():
        print(f"  {term:<9} MSE {e['mse']:.3e}  relative RMS {e['relative_rms']:.3f}")
    out = {"benchmark": "delan_character", "quick": args.quick, "seed": args.seed, "data": str(args.data),
           "model": "hybrid_felan.models.delan.DeLaN" if project_delan()[0] is not None else
           "the benchmark's own DeLaN network (delan_training_step.DelanNet)",
           "project_delan_missing": project_delan()[1], "train_samples": len(train), "test_samples": len(test),
           "test_characters": list(TEST_CHARACTERS), "reference_test_mse": REFERENCE_TEST_MSE,
           "reference_minutes": list(REFERENCE_MINUTES),
           "below_reference_mse": result["test_torque_mse"] < REFERENCE_TEST_MSE,
           "within_fifth_of_reference_time": minutes <= REFERENCE_MINUTES[1] / 5,
           "tuned_here": tuned is not None, **result, "machine": machine_notes()}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=2, default=float))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
