"""Command line for retraining a benchmark NNDM and writing it as ``.npz``.

``python -m milpreach.systems.train pendulum|dubins [--seed S] [--out PATH]``; the shipped
models were made with the defaults and ``--out milpreach/systems/models/<system>.npz``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from milpreach.systems._training import (
    DTYPES,
    TrainRecipe,
    TrainResult,
    relative_mse,
    sample_increments,
    train_and_save,
    train_system,
)

__all__ = ["TrainRecipe", "TrainResult", "main", "relative_mse", "sample_increments", "train_and_save", "train_system"]


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m milpreach.systems.train pendulum|dubins [--seed S] [--out PATH]``."""
    parser = argparse.ArgumentParser(
        prog="python -m milpreach.systems.train",
        description="Train a benchmark NNDM (RK4 increments of the RobotZoo.jl dynamics) and save it as .npz.",
    )
    parser.add_argument("system", choices=["pendulum", "dubins"])
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--out", default=None, help="output .npz (default ./<system>.npz)")
    defaults = TrainRecipe()
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--n-samples", type=int, default=defaults.n_samples)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--hidden", type=int, nargs="+", default=list(defaults.hidden))
    parser.add_argument("--dtype", choices=list(DTYPES), default=defaults.dtype)
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)
    path, metrics = train_and_save(
        args.system,
        out=args.out,
        seed=args.seed,
        progress=not args.no_progress,
        epochs=args.epochs,
        n_samples=args.n_samples,
        batch_size=args.batch_size,
        lr=args.lr,
        hidden=tuple(args.hidden),
        dtype=args.dtype,
        threads=args.threads,
    )
    print(json.dumps({"path": str(path), **metrics}, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
