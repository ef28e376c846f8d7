"""Command line for retraining a benchmark NNDM and writing it as ``.npz``.

``python -m milpreach.systems.train pendulum|dubins|unicycle [--size S] [--seed S] [--out PATH]``;
the shipped models were made with the defaults (each system's recipe) and
``--out milpreach/systems/models/<name>.npz``, ``<name>`` e.g. ``unicycle-4x256``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from milpreach.core.errors import ValidationError
from milpreach.systems._training import (
    DTYPES,
    TrainRecipe,
    TrainResult,
    relative_mse,
    sample_increments,
    train_and_save,
    train_system,
)
from milpreach.systems.base import UNICYCLE_SIZES, get_spec

__all__ = ["TrainRecipe", "TrainResult", "main", "relative_mse", "sample_increments", "train_and_save", "train_system"]


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``python -m milpreach.systems.train SYSTEM [--size S] [--seed S] [--out PATH] ...``."""
    parser = argparse.ArgumentParser(
        prog="python -m milpreach.systems.train",
        description="Train a benchmark NNDM (RK4 increments of its true dynamics) and save it as .npz.",
    )
    parser.add_argument("system", choices=["pendulum", "dubins", "unicycle"])
    parser.add_argument(
        "--size", choices=list(UNICYCLE_SIZES), default=None, help="unicycle network size (default 2x32)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--out", default=None, help="output .npz (default ./<name>.npz)")
    # None keeps the value of the system's recipe (TrainRecipe's defaults, the unicycle's sizes).
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--n-samples", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--lr", type=float, default=None)
    parser.add_argument("--hidden", type=int, nargs="+", default=None)
    parser.add_argument("--dtype", choices=list(DTYPES), default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)
    try:
        name = get_spec(args.system, args.size).name
    except ValidationError as exc:
        parser.error(str(exc))
    path, metrics = train_and_save(
        name,
        out=args.out,
        seed=args.seed,
        progress=not args.no_progress,
        epochs=args.epochs,
        n_samples=args.n_samples,
        batch_size=args.batch_size,
        lr=args.lr,
        hidden=None if args.hidden is None else tuple(args.hidden),
        dtype=args.dtype,
        threads=args.threads,
    )
    print(json.dumps({"path": str(path), **metrics}, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
