"""``hybrid-felan split``: a data set into a training and a test part, by time.

:meth:`TrajectoryDataset.split_by_time` cuts every trajectory at the same fraction of its samples: the first
``--train-fraction`` of each trajectory is the training part, the rest the test part (a data set of several
trajectories gives both parts a piece of each; never shuffled samples, so the test part is later motion).
``--every N`` first keeps every N-th sample of the whole data set (``data.select(np.arange(0, len(data), N))``,
the real-Panda benchmark's subsampling, N = 5), then splits.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from hybrid_felan.errors import ConfigError

HELP = "Split a data set into train and test parts by time (each trajectory cut at the same fraction)."

__all__ = ["HELP", "add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="data set (.npz)")
    parser.add_argument("--train-fraction", type=float, default=0.6,
                        help="fraction of each trajectory's samples in the training part (default 0.6)")
    parser.add_argument("--every", type=int, default=1, metavar="N",
                        help="keep every N-th sample before splitting (default 1: all)")
    parser.add_argument("--out-train", type=Path, required=True, help="training part (.npz)")
    parser.add_argument("--out-test", type=Path, required=True, help="test part (.npz)")
    parser.add_argument("--force", action="store_true", help="replace existing outputs")


def run(args: argparse.Namespace) -> int:
    from hybrid_felan.data import TrajectoryDataset
    from hybrid_felan.io import check_output
    from hybrid_felan.tools.commands.import_data import write_dataset

    if not (np.isfinite(args.train_fraction) and 0 < args.train_fraction < 1):
        raise ConfigError(f"--train-fraction must be in (0, 1), got {args.train_fraction:g}")
    if args.every < 1:
        raise ConfigError(f"--every must be a positive integer, got {args.every}")
    for flag, path in (("--out-train", args.out_train), ("--out-test", args.out_test)):
        if path.suffix != ".npz":
            raise ConfigError(f"{flag} {path}: a data set is written as .npz")
    if args.out_train.expanduser().resolve() == args.out_test.expanduser().resolve():
        raise ConfigError(f"--out-train and --out-test are the same file {args.out_train}")
    train_path = check_output(args.out_train, force=args.force, what="training part", flag="--out-train",
                              inputs=(args.data,))
    test_path = check_output(args.out_test, force=args.force, what="test part", flag="--out-test",
                             inputs=(args.data,))
    data = TrajectoryDataset.load(args.data)
    n_in = len(data)
    if args.every > 1:
        data = data.select(np.arange(0, n_in, args.every))
    for tr in data.trajectories:
        n = int(np.sum(data.trajectory == tr))
        k = int(round(args.train_fraction * n))
        if k == 0 or k == n:
            raise ConfigError(f"{args.data}: trajectory {tr} has {n} sample{'s' if n != 1 else ''}"
                              + (f" after --every {args.every}" if args.every > 1 else "")
                              + f"; --train-fraction {args.train_fraction:g} leaves one part of it empty")
    train, test = data.split_by_time(args.train_fraction)
    note = {"source": str(args.data), "train_fraction": args.train_fraction, "every": args.every,
            "method": "TrajectoryDataset.split_by_time: first fraction of each trajectory's samples"}
    train = dataclasses.replace(train, metadata={**train.metadata, "split": {**note, "part": "train"}})
    test = dataclasses.replace(test, metadata={**test.metadata, "split": {**note, "part": "test"}})
    write_dataset(train, train_path)
    write_dataset(test, test_path)
    print(f"{args.data}: {n_in} samples" + (f", every {args.every}th kept: {len(data)}" if args.every > 1 else "")
          + f"; train {len(train)} -> {train_path}, test {len(test)} -> {test_path}", file=sys.stdout)
    return 0
