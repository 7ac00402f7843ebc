"""Mini-batch training of torch modules: seeded, checkpointed, resumable, with validation early stopping.

Every learned model of the toolkit (DeLaN, FeLaN, modular FeLaN, the hybrid) calls :func:`train` from its
``fit``. The loop is deliberately plain: Adam(W), an optional learning-rate schedule, gradient clipping,
validation-based early stopping that restores the best weights, atomic checkpoints (temporary file, fsync,
rename: :func:`hybrid_felan.io.atomic_path`) and a resume that continues bit-exactly as if the run had not been
interrupted (on CPU, for a given seed). A checkpoint records a fingerprint of its training and validation data
(:func:`data_fingerprint`); a resume with other data is refused.

``loss_fn(module, batch) -> (loss, logs)`` receives a dict of tensors (the rows of one mini-batch) and returns
the scalar loss tensor and a dict of floats to log; the logs are averaged over each epoch (weighted by the
batch size) and shown on the progress bar (tqdm, on stderr).

A Ctrl-C (SIGINT, in the main thread) during :func:`train` stops the run after the current batch: the
checkpoint (when ``checkpoint_path`` is set) records the position inside the epoch, so a resume finishes that
epoch with the same batches; the module gets the best weights so far and the history says
``stopped_reason="interrupted"``. A second Ctrl-C raises ``KeyboardInterrupt`` at once. A ``KeyboardInterrupt``
raised by the code itself (``loss_fn``, a backward hook) abandons the current batch and is handled the same way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch

from ..config import Config, is_integer, is_number
from ..errors import ConfigError, DatasetError
from ..io import atomic_path

__all__ = [
    "TrainingConfig",
    "TrainingHistory",
    "LossFn",
    "train",
    "check_checkpoint",
    "data_fingerprint",
    "dataset_tensors",
    "split_tensors_by_trajectory",
    "parameter_count",
    "torch_dtype",
    "LR_SCHEDULES",
    "OPTIMIZERS",
]

LossFn = Callable[[torch.nn.Module, dict], "tuple[torch.Tensor, dict[str, float]]"]

LR_SCHEDULES = ("constant", "step", "exponential", "cosine")
OPTIMIZERS = ("adam", "adamw")
_DTYPES = {"float64": torch.float64, "float32": torch.float32}
#: settings that may differ between a checkpointed run and its resumption
_RESUMABLE_CHANGES = frozenset({"epochs", "max_seconds", "progress", "checkpoint_every", "checkpoint_path", "resume"})
_CHECKPOINT_VERSION = 2  # 2: the data fingerprints
_CHECKPOINT_KEYS = ("version", "config", "data", "module", "optimizer", "torch_rng", "shuffle_rng", "state")


def torch_dtype(name: str) -> torch.dtype:
    """``"float64"`` / ``"float32"`` -> the torch dtype; ConfigError otherwise."""
    try:
        return _DTYPES[name]
    except KeyError:
        raise ConfigError(f"unknown dtype {name!r}; valid dtypes: {', '.join(_DTYPES)}") from None


@dataclass(frozen=True)
class TrainingConfig(Config):
    """Settings of :func:`train` (a :class:`~hybrid_felan.config.Config`: ``from_dict`` rejects unknown keys
    and fills missing ones with the defaults below).

    Attributes
    ----------
    epochs : int
        Maximum number of passes over the training data.
    batch_size : int
        Mini-batch size (the last batch of an epoch may be smaller).
    lr : float
        Initial learning rate.
    weight_decay : float
        L2 penalty (``adam``) or decoupled weight decay (``adamw``).
    optimizer : {"adam", "adamw"}
    lr_schedule : {"constant", "step", "exponential", "cosine"}
        ``step``: multiply by ``lr_gamma`` every ``lr_step`` epochs; ``exponential``: by ``lr_gamma`` each
        epoch; ``cosine``: cosine annealing from ``lr`` to ``lr_min`` over the run, which ends at ``epochs``
        or at the ``max_seconds`` budget, whichever comes first: the schedule's progress at an epoch is the
        largest of the epoch fraction ``epoch / (epochs - 1)``, the time fraction ``(seconds elapsed in this
        run + the previous epoch's duration) / max_seconds`` (the projected end of the epoch) and the
        previous epoch's progress, so a time-capped run still ends near ``lr_min`` and the rate never rises
        again (not after a resume with more epochs either). With ``max_seconds`` a cosine run depends on the
        machine's speed; without it, it is exactly reproducible.
    lr_gamma, lr_step, lr_min : float, int, float
        Parameters of the schedule.
    patience : int or None
        Stop after this many epochs without a validation-loss improvement (None: never stop early).
    min_delta : float
        An improvement must lower the best validation loss by more than this.
    val_fraction : float
        Fraction of the training trajectories held out for validation when no validation data are passed
        (0: no validation). The split is by whole trajectories (needs a ``"trajectory"`` tensor), drawn with
        ``seed``.
    seed : int
        Seeds the shuffling generator and torch's global generator: the same seed repeats a CPU run exactly.
    checkpoint_path : str or None
        File of the atomic checkpoint (module, optimizer, schedule, epoch, RNG states, config, history and the
        fingerprints of the training and validation data).
    checkpoint_every : int
        Write a checkpoint every this many epochs (0: only at the end) when ``checkpoint_path`` is set.
    resume : bool
        Continue from ``checkpoint_path`` when it exists (bit-exact continuation on CPU); the data must be the
        checkpoint's (same fingerprints).
    progress : bool
        Show a tqdm bar with the losses (on stderr), one step per epoch.
    max_seconds : float or None
        Wall-time budget in seconds of one call of :func:`train` (a resumed run gets a new budget); checked
        after each epoch.
    grad_clip : float or None
        Clip the global gradient norm to this value.
    dtype : {"float64", "float32"}
        Floating dtype of the module and the data during training.
    shuffle : bool
        Reshuffle the training rows each epoch.
    """

    epochs: int = 100
    batch_size: int = 512
    lr: float = 1e-3
    weight_decay: float = 0.0
    optimizer: str = "adam"
    lr_schedule: str = "constant"
    lr_gamma: float = 0.5
    lr_step: int = 100
    lr_min: float = 0.0
    patience: int | None = None
    min_delta: float = 0.0
    val_fraction: float = 0.0
    seed: int = 0
    checkpoint_path: str | None = None
    checkpoint_every: int = 0
    resume: bool = False
    progress: bool = False
    max_seconds: float | None = None
    grad_clip: float | None = None
    dtype: str = "float64"
    shuffle: bool = True

    def __post_init__(self):
        need, is_int, is_num = self.require, is_integer, is_number
        need(is_int(self.epochs) and self.epochs >= 0, "epochs", "an integer >= 0")
        need(is_int(self.batch_size) and self.batch_size >= 1, "batch_size", "an integer >= 1")
        need(is_num(self.lr) and self.lr > 0, "lr", "a number > 0")
        need(is_num(self.weight_decay) and self.weight_decay >= 0, "weight_decay", "a number >= 0")
        need(self.optimizer in OPTIMIZERS, "optimizer", f"one of {', '.join(OPTIMIZERS)}")
        need(self.lr_schedule in LR_SCHEDULES, "lr_schedule", f"one of {', '.join(LR_SCHEDULES)}")
        need(is_num(self.lr_gamma) and 0 < self.lr_gamma <= 1, "lr_gamma", "a number in (0, 1]")
        need(is_int(self.lr_step) and self.lr_step >= 1, "lr_step", "an integer >= 1")
        need(is_num(self.lr_min) and 0 <= self.lr_min <= self.lr, "lr_min", "a number in [0, lr]")
        need(self.patience is None or (is_int(self.patience) and self.patience >= 1), "patience",
             "None or an integer >= 1")
        need(is_num(self.min_delta) and self.min_delta >= 0, "min_delta", "a number >= 0")
        need(is_num(self.val_fraction) and 0 <= self.val_fraction < 1, "val_fraction", "a number in [0, 1)")
        need(is_int(self.seed), "seed", "an integer")
        need(self.checkpoint_path is None or isinstance(self.checkpoint_path, (str, os.PathLike)),
             "checkpoint_path", "None or a path")
        need(is_int(self.checkpoint_every) and self.checkpoint_every >= 0, "checkpoint_every", "an integer >= 0")
        need(isinstance(self.resume, bool), "resume", "a bool")
        need(not self.resume or self.checkpoint_path is not None, "resume", "False when checkpoint_path is None")
        need(isinstance(self.progress, bool), "progress", "a bool")
        need(self.max_seconds is None or (is_num(self.max_seconds) and self.max_seconds > 0), "max_seconds",
             "None or a number > 0")
        need(self.grad_clip is None or (is_num(self.grad_clip) and self.grad_clip > 0), "grad_clip",
             "None or a number > 0")
        need(self.dtype in _DTYPES, "dtype", f"one of {', '.join(_DTYPES)}")
        need(isinstance(self.shuffle, bool), "shuffle", "a bool")
        if self.checkpoint_path is not None:
            object.__setattr__(self, "checkpoint_path", str(self.checkpoint_path))


@dataclass(frozen=True)
class TrainingHistory:
    """What :func:`train` did.

    Attributes
    ----------
    train_loss : tuple of float
        Mean training loss of each epoch (weighted by batch size, measured during the epoch).
    val_loss : tuple of float, or None
        Validation loss after each epoch (None without validation data).
    logs : tuple of dict
        Per epoch, the mean of every log value of ``loss_fn`` (``"val/<name>"`` for validation).
    lr : tuple of float
        Learning rate used in each epoch.
    best_epoch : int
        0-based epoch whose weights the module holds at the end (lowest validation loss; the last epoch
        without validation data); -1 when no epoch ran.
    best_val_loss : float or None
    epochs_run : int
    wall_time : float
        Seconds spent in training epochs, summed over resumed runs.
    stopped_reason : {"epochs", "patience", "max_seconds", "interrupted", "nothing_to_do"}
        ``"interrupted"``: a Ctrl-C (or ``KeyboardInterrupt``) stopped the run; its checkpoint, when
        ``checkpoint_path`` is set, resumes it.
    resumed_from_epoch : int or None
        Number of epochs already done in the checkpoint this run resumed from.
    """

    train_loss: tuple
    val_loss: tuple | None
    logs: tuple
    lr: tuple
    best_epoch: int
    best_val_loss: float | None
    epochs_run: int
    wall_time: float
    stopped_reason: str
    resumed_from_epoch: int | None = None

    def to_dict(self) -> dict:
        """JSON-able dict (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["train_loss"] = list(self.train_loss)
        d["val_loss"] = None if self.val_loss is None else list(self.val_loss)
        d["logs"] = [dict(x) for x in self.logs]
        d["lr"] = list(self.lr)
        return d


# ---------------------------------------------------------------------------------------------- data helpers
def dataset_tensors(dataset, *, dtype: str = "float64", extras: tuple = (), with_trajectory: bool = True) -> dict:
    """Tensors of a TrajectoryDataset for :func:`train`.

    Returns
    -------
    dict
        ``q`` (N, nq), ``v``, ``a``, ``tau`` (N, nv) in ``dtype``; ``trajectory`` (N,) int64 when
        ``with_trajectory``; every named extra (float extras in ``dtype``).
    """
    dt = torch_dtype(dtype)
    out = {k: torch.as_tensor(np.asarray(getattr(dataset, k)), dtype=dt) for k in ("q", "v", "a", "tau")}
    if with_trajectory:
        out["trajectory"] = torch.as_tensor(np.asarray(dataset.trajectory), dtype=torch.int64)
    for name in extras:
        if name not in dataset.extras:
            raise DatasetError(f"data set has no extra {name!r}; it has: {', '.join(sorted(dataset.extras)) or 'none'}")
        x = np.asarray(dataset.extras[name])
        out[name] = torch.as_tensor(x, dtype=dt if x.dtype.kind == "f" else None)
    return out


def _n_rows(data: Mapping[str, torch.Tensor], what: str) -> int:
    if not data:
        raise DatasetError(f"{what} data are empty (no tensors)")
    sizes = {}
    for k, x in data.items():
        if not isinstance(x, torch.Tensor) or x.ndim == 0:
            raise DatasetError(f"{what} data field {k!r} must be a tensor with a leading sample axis")
        sizes[k] = x.shape[0]
    if len(set(sizes.values())) != 1:
        raise DatasetError(f"{what} data fields have different numbers of rows: {sizes}")
    n = next(iter(sizes.values()))
    if n == 0:
        raise DatasetError(f"{what} data have no rows")
    return n


def split_tensors_by_trajectory(data: Mapping[str, torch.Tensor], fraction: float, *, seed: int) -> tuple[dict, dict]:
    """Split tensor data into (train, validation) by whole trajectories (the ``"trajectory"`` tensor).

    The validation trajectories are drawn as in ``TrajectoryDataset.split_by_trajectory`` (same rule, same
    seed -> same trajectories).
    """
    if "trajectory" not in data:
        raise DatasetError("val_fraction > 0 needs a 'trajectory' tensor in the training data (or pass val_data)")
    traj = data["trajectory"].cpu().numpy()
    trajs = np.unique(traj)
    if len(trajs) < 2:
        raise DatasetError("val_fraction > 0 needs at least two trajectories in the training data (or pass val_data)")
    k = min(max(1, int(round(fraction * len(trajs)))), len(trajs) - 1)
    chosen = np.random.default_rng(seed).choice(trajs, size=k, replace=False)
    is_val = torch.as_tensor(np.isin(traj, chosen))
    return ({key: x[~is_val] for key, x in data.items()}, {key: x[is_val] for key, x in data.items()})


def parameter_count(module: torch.nn.Module, *, trainable_only: bool = True) -> int:
    """Number of scalar parameters of a module (trainable only by default)."""
    return int(sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only))


def _cast(data: Mapping[str, torch.Tensor], dt: torch.dtype) -> dict:
    return {k: (x.to(dt) if x.is_floating_point() else x) for k, x in data.items()}


# ---------------------------------------------------------------------------------------------- the loop
def _lr_at(config: TrainingConfig, epoch: int, state: dict | None = None, elapsed: float = 0.0,
           last_epoch: float = 0.0) -> float:
    """Learning rate of 0-based ``epoch``.

    The step and exponential schedules are closed forms of the epoch. The cosine schedule's progress
    ``p = max(p_previous, epoch / (epochs - 1), (elapsed + last_epoch) / max_seconds)`` (clipped to 1) is kept
    in ``state["lr_progress"]`` (saved with the checkpoint); ``elapsed`` is the seconds since this run started
    and ``last_epoch`` the previous epoch's duration (s).
    """
    c = config
    if c.lr_schedule == "constant":
        return c.lr
    if c.lr_schedule == "step":
        return c.lr * c.lr_gamma ** (epoch // c.lr_step)
    if c.lr_schedule == "exponential":
        return c.lr * c.lr_gamma ** epoch
    span = max(c.epochs - 1, 1)  # cosine
    p = min(epoch, span) / span
    if state is not None:
        p = max(p, state.get("lr_progress", 0.0))
        if c.max_seconds is not None:
            p = max(p, (elapsed + last_epoch) / c.max_seconds)
        p = min(p, 1.0)
        state["lr_progress"] = p
    return c.lr_min + 0.5 * (c.lr - c.lr_min) * (1.0 + math.cos(math.pi * p))


def _make_optimizer(module: torch.nn.Module, config: TrainingConfig) -> torch.optim.Optimizer:
    params = [p for p in module.parameters() if p.requires_grad]
    if not params:
        raise ConfigError("the module has no trainable parameters")
    cls = torch.optim.Adam if config.optimizer == "adam" else torch.optim.AdamW
    # foreach=False: one kernel per parameter, identical results across runs and resumes
    return cls(params, lr=config.lr, weight_decay=config.weight_decay, foreach=False)


@contextlib.contextmanager
def _deterministic():
    """Deterministic torch algorithms for the duration of training, then the caller's setting again."""
    before = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn_only)


def _evaluate(module, loss_fn, data: dict, n: int, batch_size: int) -> tuple[float, dict]:
    """Mean loss and logs over ``data`` in order, weights unchanged (gradients enabled: Lagrangian losses
    differentiate through the network)."""
    was_training = module.training
    module.eval()
    total, logs = 0.0, {}
    try:
        with torch.enable_grad():
            for start in range(0, n, batch_size):
                idx = slice(start, min(start + batch_size, n))
                batch = {k: x[idx] for k, x in data.items()}
                loss, batch_logs = loss_fn(module, batch)
                w = idx.stop - idx.start
                total += float(loss.detach()) * w
                for k, v in batch_logs.items():
                    logs[k] = logs.get(k, 0.0) + float(v) * w
    finally:
        module.train(was_training)
    module.zero_grad(set_to_none=True)
    return total / n, {k: v / n for k, v in logs.items()}


def _atomic_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def data_fingerprint(data: Mapping[str, torch.Tensor] | None) -> dict | None:
    """A fingerprint of tensor data: ``{"sha256": hex, "rows": N, "fields": {name: [dtype, shape]}}`` (None for
    None). The sha256 covers every field's name, dtype, shape and bytes (in name order): equal data give equal
    fingerprints, and any changed value, row, field or dtype another one."""
    if data is None:
        return None
    digest = hashlib.sha256()
    fields = {}
    for name in sorted(data):
        x = data[name]
        x = x.detach().cpu().contiguous() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
        fields[name] = [str(x.dtype).removeprefix("torch."), list(x.shape)]
        digest.update(f"{name}|{fields[name][0]}|{fields[name][1]}|".encode())
        digest.update(x.numpy().tobytes() if x.dtype != torch.bfloat16 else x.float().numpy().tobytes())
    rows = next((int(f[1][0]) for f in fields.values() if f[1]), 0)
    return {"sha256": digest.hexdigest(), "rows": rows, "fields": fields}


def _check_same_data(saved: dict, now: dict, path: Path) -> None:
    """Refuse to resume a checkpoint on other training or validation data than it was trained on."""
    for key, what in (("train", "training"), ("val", "validation")):
        a, b = saved.get(key), now.get(key)
        if (a or {}).get("sha256") == (b or {}).get("sha256"):
            continue

        def describe(fp):
            return "none" if fp is None else f"{fp['rows']} rows, sha256 {fp['sha256'][:12]}"

        raise ConfigError(f"checkpoint {path} was trained on other {what} data ({describe(a)}) than this run's "
                          f"({describe(b)}); resume with the data it was trained on or start a new run")


def _check_resumable(saved: dict, config: TrainingConfig, path: Path) -> None:
    now = config.to_dict()
    diff = sorted(k for k in now if k not in _RESUMABLE_CHANGES and saved.get(k) != now[k])
    if diff:
        changes = ", ".join(f"{k} {saved.get(k)!r} -> {now[k]!r}" for k in diff)
        raise ConfigError(f"checkpoint {path} was written with different training settings ({changes}); a "
                          "resume may change only epochs and max_seconds")


def _read_checkpoint(path: Path) -> dict:
    from .persistence import read_torch_file

    ckpt = read_torch_file(path, what="checkpoint")
    if not isinstance(ckpt, dict) or ckpt.get("version") != _CHECKPOINT_VERSION:
        version = ckpt.get("version") if isinstance(ckpt, dict) else None
        raise ConfigError(f"checkpoint {path} has version {version!r}, expected {_CHECKPOINT_VERSION} (written by "
                          "another version of hybrid_felan: start a new run)")
    missing = [k for k in _CHECKPOINT_KEYS if k not in ckpt]
    if missing or not isinstance(ckpt["state"], dict) or "epoch" not in ckpt["state"]:
        raise ConfigError(f"checkpoint {path} is damaged: it lacks {', '.join(missing) or 'state.epoch'}")
    return ckpt


def check_checkpoint(path, config: TrainingConfig) -> int:
    """Check, before any work, that ``config`` can resume the checkpoint at ``path``; its completed epochs.

    Parameters
    ----------
    path : path
        The checkpoint file :func:`train` writes.
    config : TrainingConfig
        The settings of the run that would resume (only ``epochs``, ``max_seconds`` and the bookkeeping
        fields ``progress``, ``checkpoint_every``, ``checkpoint_path``, ``resume`` may differ).

    Raises
    ------
    ConfigError
        No such file, an unreadable checkpoint or one written with other training settings.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"nothing to resume: no checkpoint {path} (a run writes it when it ends, is "
                          "interrupted, or every checkpoint_every epochs)")
    ckpt = _read_checkpoint(path)
    _check_resumable(ckpt["config"], config, path)
    return int(ckpt["state"]["epoch"])


def train(
    module: torch.nn.Module,
    loss_fn: LossFn,
    train_data: Mapping[str, torch.Tensor],
    val_data: Mapping[str, torch.Tensor] | None,
    config: TrainingConfig,
) -> TrainingHistory:
    """Train ``module`` in place by mini-batch Adam(W) on ``loss_fn``; return what happened.

    Parameters
    ----------
    module : torch.nn.Module
        Converted to ``config.dtype``; holds the best-validation weights on return.
    loss_fn : callable ``(module, batch: dict[str, Tensor]) -> (loss: Tensor, logs: dict[str, float])``
    train_data, val_data : dict name -> Tensor (N, ...)
        Equal row counts within each dict. Without ``val_data`` and with ``config.val_fraction > 0`` the
        validation trajectories are split off ``train_data`` (:func:`split_tensors_by_trajectory`).
    config : TrainingConfig

    Returns
    -------
    TrainingHistory
        ``stopped_reason="interrupted"`` after a Ctrl-C (see the module docstring): the checkpoint, when
        ``checkpoint_path`` is set, holds the position inside the epoch and the module the best weights so far.

    Raises
    ------
    ConfigError
        Bad settings, a module without parameters, a checkpoint written with other settings or on other
        training / validation data (see :func:`data_fingerprint`), an unreadable checkpoint.
    DatasetError
        Empty or ragged data, a requested validation split that is impossible.
    """
    if not isinstance(config, TrainingConfig):
        raise ConfigError(f"config must be a TrainingConfig, got {type(config).__name__}")
    dt = torch_dtype(config.dtype)
    module.to(dt)
    fingerprints = {"train": data_fingerprint(train_data), "val": data_fingerprint(val_data)}
    train_data, val_data = _prepare_data(train_data, val_data, config, dt)
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    optimizer = _make_optimizer(module, config)
    ckpt_path = None if config.checkpoint_path is None else Path(config.checkpoint_path)
    state, resumed_from = _resume(ckpt_path, config, module, optimizer, gen, fingerprints)

    def checkpoint():
        if ckpt_path is not None:
            _atomic_save({
                "version": _CHECKPOINT_VERSION, "config": config.to_dict(), "data": fingerprints,
                "module": module.state_dict(),
                "optimizer": optimizer.state_dict(), "torch_rng": torch.get_rng_state(),
                "shuffle_rng": gen.get_state(), "state": state,
            }, ckpt_path)

    stopped = "epochs"
    if state["epoch"] >= config.epochs:
        stopped = "nothing_to_do" if resumed_from is None else "epochs"
    if config.patience is not None and val_data is not None and state["bad_epochs"] >= config.patience:
        stopped = "patience"
    bar = _progress_bar(config, state)
    run_start = time.perf_counter()
    last_epoch = 0.0
    module.train()
    try:
        with _deterministic(), _InterruptRequest() as interrupt:
            while state["epoch"] < config.epochs and stopped in ("epochs", "nothing_to_do"):
                t0 = time.perf_counter()
                epoch = state["epoch"]
                partial = state.pop("partial", None)  # an epoch an interruption left unfinished
                lr = partial["lr"] if partial is not None else _lr_at(config, epoch, state, t0 - run_start,
                                                                       last_epoch)
                mean_loss, logs, position = _train_epoch(module, loss_fn, optimizer, train_data, gen, config,
                                                         epoch, lr, interrupt, partial)
                if position["next"] < position["n"]:  # interrupted inside the epoch
                    state["partial"] = position
                    state["wall_time"] += time.perf_counter() - t0
                    stopped = "interrupted"
                    break
                try:
                    _validate(module, loss_fn, val_data, config, state, epoch, logs)
                except KeyboardInterrupt:  # trained through, not scored: a resume scores it
                    state["partial"] = position
                    state["wall_time"] += time.perf_counter() - t0
                    stopped = "interrupted"
                    break
                state["train_loss"].append(mean_loss)
                state["lr"].append(lr)
                state["logs"].append(logs)
                state["epoch"] = epoch + 1
                last_epoch = time.perf_counter() - t0
                state["wall_time"] += last_epoch
                stopped = "interrupted" if interrupt.requested else _stop_reason(config, state,
                                                                                  val_data is not None, run_start)
                if config.checkpoint_every and state["epoch"] % config.checkpoint_every == 0:
                    checkpoint()
                _advance_bar(bar, state, val_data is not None)
                if stopped != "epochs":
                    break
    finally:
        if bar is not None:
            bar.close()
    checkpoint()  # the un-restored state: a resume continues the run, not the best epoch
    if val_data is not None and state["best_state"] is not None:
        module.load_state_dict(state["best_state"])
    return _history(state, val_data is not None, stopped, resumed_from)


class _InterruptRequest:
    """While active in the main thread, the first SIGINT (Ctrl-C) only sets ``requested`` (the loop stops after
    the current batch); a second one raises ``KeyboardInterrupt`` as usual. Elsewhere, or when the program has
    its own SIGINT handler, nothing changes."""

    def __enter__(self):
        self.requested = False
        self._previous = None
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc) -> bool:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False


def _prepare_data(train_data, val_data, config: TrainingConfig, dt: torch.dtype) -> tuple[dict, dict | None]:
    """Cast to the training dtype, split the validation trajectories off when asked, check the row counts."""
    train_data = _cast(train_data, dt)
    if val_data is None and config.val_fraction > 0:
        train_data, val_data = split_tensors_by_trajectory(train_data, config.val_fraction, seed=config.seed)
    _n_rows(train_data, "training")
    if val_data is not None:
        val_data = _cast(val_data, dt)
        _n_rows(val_data, "validation")
    return train_data, val_data


def _resume(ckpt_path: Path | None, config: TrainingConfig, module, optimizer, gen,
            fingerprints: dict) -> tuple[dict, int | None]:
    """The run's state: fresh, or restored (module, optimizer, RNGs) from the checkpoint when resuming (on the
    data whose ``fingerprints`` it recorded)."""
    state = {"epoch": 0, "train_loss": [], "val_loss": [], "logs": [], "lr": [], "best_val": math.inf,
             "best_epoch": -1, "best_state": None, "bad_epochs": 0, "wall_time": 0.0}
    if not (config.resume and ckpt_path is not None and ckpt_path.exists()):
        return state, None
    ckpt = _read_checkpoint(ckpt_path)
    _check_resumable(ckpt["config"], config, ckpt_path)
    _check_same_data(ckpt["data"], fingerprints, ckpt_path)
    try:
        module.load_state_dict(ckpt["module"])
    except RuntimeError as err:
        raise ConfigError(f"checkpoint {ckpt_path} does not fit this model: {err}") from err
    optimizer.load_state_dict(ckpt["optimizer"])
    torch.set_rng_state(ckpt["torch_rng"])
    gen.set_state(ckpt["shuffle_rng"])
    return ckpt["state"], ckpt["state"]["epoch"]


def _train_epoch(module, loss_fn, optimizer, train_data: dict, gen, config: TrainingConfig, epoch: int,
                 lr: float, interrupt: _InterruptRequest, partial: dict | None) -> tuple[float, dict, dict]:
    """One pass over the (shuffled) training rows, or the rest of the interrupted one in ``partial``.

    Returns the sample-weighted mean loss and logs of the epoch and its position (``order``, ``next`` row,
    ``n`` rows, running ``total`` and ``logs``, ``lr``): ``next < n`` when an interruption stopped it.
    """
    n_train = _n_rows(train_data, "training")
    for group in optimizer.param_groups:
        group["lr"] = lr
    if partial is not None:
        order, start = partial["order"], int(partial["next"])
        total, logs = float(partial["total"]), dict(partial["logs"])
    else:
        order = torch.randperm(n_train, generator=gen) if config.shuffle else torch.arange(n_train)
        start, total, logs = 0, 0.0, {}
    while start < n_train and not interrupt.requested:
        idx = order[start:start + config.batch_size]
        try:
            batch = {k: x[idx] for k, x in train_data.items()}
            optimizer.zero_grad(set_to_none=True)
            loss, batch_logs = loss_fn(module, batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training loss became {float(loss)} in epoch {epoch}")
            loss.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(module.parameters(), config.grad_clip, foreach=False)
            optimizer.step()
        except KeyboardInterrupt:  # this batch is abandoned; a resume starts with it
            optimizer.zero_grad(set_to_none=True)
            interrupt.requested = True
            break
        w = int(idx.numel())
        total += float(loss.detach()) * w
        for k, v in batch_logs.items():
            logs[k] = logs.get(k, 0.0) + float(v) * w
        start += w
    position = {"order": order, "next": start, "n": n_train, "total": total, "logs": logs, "lr": lr}
    return total / n_train, {k: v / n_train for k, v in logs.items()}, position


def _validate(module, loss_fn, val_data: dict | None, config: TrainingConfig, state: dict, epoch: int,
              logs: dict) -> None:
    """Score the validation set (keeping the best weights and the patience count in ``state``)."""
    if val_data is None:
        state["best_epoch"] = epoch
        return
    val_loss, val_logs = _evaluate(module, loss_fn, val_data, _n_rows(val_data, "validation"), config.batch_size)
    logs.update({f"val/{k}": v for k, v in val_logs.items()})
    state["val_loss"].append(val_loss)
    if val_loss < state["best_val"] - config.min_delta:
        state["best_val"], state["best_epoch"], state["bad_epochs"] = val_loss, epoch, 0
        state["best_state"] = {k: v.detach().clone() for k, v in module.state_dict().items()}
    else:
        state["bad_epochs"] += 1


def _stop_reason(config: TrainingConfig, state: dict, has_val: bool, run_start: float) -> str:
    if config.patience is not None and has_val and state["bad_epochs"] >= config.patience:
        return "patience"
    if config.max_seconds is not None and time.perf_counter() - run_start >= config.max_seconds:
        return "max_seconds"
    return "epochs"


def _progress_bar(config: TrainingConfig, state: dict):
    if not config.progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=config.epochs, initial=state["epoch"], desc="train", unit="epoch", file=sys.stderr,
                dynamic_ncols=True)


def _advance_bar(bar, state: dict, has_val: bool) -> None:
    if bar is None:
        return
    post = {"loss": f"{state['train_loss'][-1]:.3e}"}
    if has_val:
        post["val"] = f"{state['val_loss'][-1]:.3e}"
        post["best"] = f"{state['best_val']:.3e}"
    bar.set_postfix(post, refresh=False)
    bar.update(1)


def _history(state: dict, has_val: bool, stopped: str, resumed_from: int | None) -> TrainingHistory:
    return TrainingHistory(
        train_loss=tuple(state["train_loss"]),
        val_loss=None if not has_val else tuple(state["val_loss"]),
        logs=tuple(dict(x) for x in state["logs"]),
        lr=tuple(state["lr"]),
        best_epoch=int(state["best_epoch"]),
        best_val_loss=None if not has_val or state["best_epoch"] < 0 else float(state["best_val"]),
        epochs_run=int(state["epoch"]),
        wall_time=float(state["wall_time"]),
        stopped_reason="nothing_to_do" if state["epoch"] == 0 and stopped != "interrupted" else stopped,
        resumed_from_epoch=resumed_from,
    )
