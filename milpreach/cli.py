"""The ``milpreach`` command: reproduce the paper, verify and compare bounds, decide VNN-LIB properties, train.

Each subcommand is a thin layer over the Python API; see ``milpreach <command> --help``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main"]

_SYSTEM_NAMES = ("pendulum", "dubins")


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers; got {text!r}") from None


def _load_network(spec: str, what: str) -> Any:
    """A ReLUNetwork from a .npz, .onnx or .nnet file."""
    from milpreach.core.network import ReLUNetwork

    path = Path(spec)
    if path.suffix == ".onnx":
        return ReLUNetwork.from_onnx(path)
    if path.suffix == ".npz":
        return ReLUNetwork.load(path)
    if path.suffix == ".nnet":
        return ReLUNetwork.from_nnet(path)
    raise SystemExit(f"{what} a .npz, .onnx or .nnet file; got {spec!r}.")


def _load_model(spec: str, state_dim: int | None, dt: float) -> tuple[Any, Any | None]:
    """An NNDM from a shipped system name or a .npz/.onnx/.nnet file, and the System if shipped."""
    from milpreach.core.nndm import NNDM

    if spec in _SYSTEM_NAMES:
        from milpreach import systems

        system = systems.pendulum() if spec == "pendulum" else systems.dubins_car()
        return system.dyn, system
    net = _load_network(spec, f"MODEL must be {' or '.join(_SYSTEM_NAMES)}, or")
    if state_dim is None:
        if net.n_out >= net.n_in:
            raise SystemExit(f"--state-dim is required: {spec} has {net.n_in} inputs and {net.n_out} outputs.")
        state_dim = net.n_out
    return NNDM(net, state_dim=state_dim, dt=dt), None


def _problem_from_args(args: argparse.Namespace) -> tuple[Any, Any, np.ndarray, float]:
    """(dyn, x0 box, nominal controls (k, n_u), eps) from the verify/compare options."""
    from milpreach.core.sets import Box

    dyn, system = _load_model(args.model, args.state_dim, args.dt)
    nx, nu = dyn.state_dim, dyn.control_dim
    if args.x0 is not None:
        center = np.array(args.x0)
    elif system is not None:
        center = np.asarray(system.X.center)
    else:
        center = np.zeros(nx)
    if center.shape != (nx,):
        raise SystemExit(f"--x0 has {center.size} values; expected {nx} (the state dimension).")
    x0 = Box.linf(center, args.x0_radius)
    u = np.zeros(nu) if args.u is None else np.array(args.u)
    if u.shape != (nu,):
        raise SystemExit(f"--u has {u.size} values; expected {nu} (the control dimension).")
    us = np.tile(u, (args.steps, 1))
    return dyn, x0, us, args.eps


def _cmd_verify(args: argparse.Namespace) -> int:
    from milpreach.analysis.verify import check_soundness

    dyn, x0, us, eps = _problem_from_args(args)
    report = check_soundness(dyn, x0, us, eps, samples=args.samples, seed=args.seed, methods=tuple(args.methods))
    print(report.table())
    print("sound: every sample inside every box" if report.ok else "UNSOUND: a sample left a box")
    return 0 if report.ok else 1


def _cmd_compare(args: argparse.Namespace) -> int:
    from milpreach.bounds.reach import reach

    dyn, x0, us, eps = _problem_from_args(args)
    exact = reach(dyn, x0, us, eps, method="exact", time_limit=args.time_limit)
    rows = []
    ok = True
    for method in args.methods:
        r = reach(dyn, x0, us, eps, method=method)
        for k, (box, hull) in enumerate(zip(r.boxes, exact.boxes, strict=True), start=1):
            inside = box.contains_box(hull, tol=1e-6 * max(1.0, float(np.abs(box.upper).max())))
            ok &= inside
            ratio = box.volume() / hull.volume() if hull.volume() > 0 else float("inf")
            rows.append((method, k, ratio, inside))
    print(f"{'method':<10} {'step':>4} {'volume / exact':>15} {'contains exact':>15}")
    for method, k, ratio, inside in rows:
        print(f"{method:<10} {k:>4} {ratio:>15.4g} {('yes' if inside else 'NO'):>15}")
    closed = exact.info.get("exact", exact.sound)
    print("exact hull: every MILP closed" if closed else "exact hull: some MILPs hit a limit (dual bounds used)")
    return 0 if ok else 1


def _cmd_train(args: argparse.Namespace) -> int:
    from milpreach.core.errors import ValidationError
    from milpreach.systems import _training as training
    from milpreach.systems.base import get_spec

    try:
        name = get_spec(args.system, args.size).name
    except ValidationError as exc:
        raise SystemExit(str(exc)) from None
    recipe: dict[str, Any] = {}
    if args.epochs is not None:
        recipe["epochs"] = args.epochs
    if args.samples is not None:
        recipe["n_samples"] = args.samples
    path, metrics = training.train_and_save(name, out=args.out, seed=args.seed, progress=not args.no_progress, **recipe)
    print(f"wrote {path}")
    for key, value in metrics.items():
        print(f"  {key}: {value}")
    return 0


def _cmd_vnnlib(args: argparse.Namespace) -> int:
    from milpreach.analysis.vnnlib import verify_property

    net = _load_network(args.net, "NET must be")
    result = verify_property(net, Path(args.prop), timeout=args.timeout, method=args.method)
    print(f"{result.verdict} ({result.vnncomp}) by {result.method} in {result.time:.3f} s")
    if result.counterexample is not None:
        x, y = result.counterexample
        print(f"counterexample: x = {np.array2string(x, precision=6)}, net(x) = {np.array2string(y, precision=6)}")
    if args.out is not None:
        Path(args.out).write_text(result.result_text())
    return {"holds": 0, "violated": 1}.get(result.verdict, 2)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from milpreach import experiments

    executor = None
    client = None
    if args.scheduler:
        try:
            from distributed import Client
        except ImportError:
            raise SystemExit("--scheduler needs the dask extra: pip install 'milpreach[dask]'") from None
        client = Client(args.scheduler)
        executor = client.get_executor()
    try:
        result = experiments.run_all(
            Path(args.out), quick=args.quick, workers=args.workers, executor=executor, progress=True
        )
    finally:
        if client is not None:
            client.close()
    print(result.summary())
    return 0


def _add_problem_options(p: argparse.ArgumentParser, methods: Sequence[str]) -> None:
    p.add_argument("model", help="pendulum | dubins | a .npz, .onnx or .nnet network file")
    p.add_argument("--state-dim", type=int, default=None, help="state size n_x (default: the network's outputs)")
    p.add_argument("--dt", type=float, default=0.1, help="sampling time (default 0.1)")
    p.add_argument("--x0", type=_floats, default=None, help="initial state center, comma-separated")
    p.add_argument("--x0-radius", type=float, default=0.05, help="half-width of the initial box (default 0.05)")
    p.add_argument("--u", type=_floats, default=None, help="nominal control, repeated every step (default 0)")
    p.add_argument("--eps", type=float, default=0.1, help="control perturbation radius (default 0.1)")
    p.add_argument("--steps", type=int, default=5, help="horizon k (default 5)")
    p.add_argument("--methods", nargs="+", default=list(methods), help=f"bound methods (default: {' '.join(methods)})")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``milpreach`` command."""
    parser = argparse.ArgumentParser(
        prog="milpreach", description="Reproduce the paper, verify and compare bounds, train models."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("reproduce", help="run the paper's experiments and write tables, figures and runs.json")
    p.add_argument("--quick", action="store_true", help="fewer episodes, same code path (about 2 minutes)")
    p.add_argument("--out", default="reproduce-out", help="output directory (default: reproduce-out)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="address of a Dask distributed scheduler (extra: dask)")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("verify", help="check by sampling that every relaxed reach box holds every trajectory")
    _add_problem_options(p, ("ibp", "per-step", "recursion", "unrolled"))
    p.add_argument("--samples", type=int, default=10_000, help="sampled trajectories (default 10000)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_verify)

    p = sub.add_parser("compare", help="compare relaxed reach boxes with the exact MILP hull")
    _add_problem_options(p, ("per-step", "recursion", "unrolled"))
    p.add_argument("--time-limit", type=float, default=None, help="seconds per MILP (dual bounds after it)")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser(
        "vnnlib",
        help="decide a VNN-LIB property for a network (exit 0 holds/unsat, 1 violated/sat, 2 unknown/timeout)",
    )
    p.add_argument("net", help="a .onnx, .nnet or .npz network file")
    p.add_argument("prop", help="a .vnnlib property file (it asserts the unsafe region)")
    p.add_argument("--timeout", type=float, default=None, help="seconds (default: none); unknown/timeout after it")
    p.add_argument("--method", choices=("bab", "milp"), default="bab", help="exact engine after CROWN (default: bab)")
    p.add_argument("--out", default=None, help="write the VNN-COMP result file (unsat | sat + counterexample | ...)")
    p.set_defaults(func=_cmd_vnnlib)

    from milpreach.systems.base import UNICYCLE_SIZES

    p = sub.add_parser("train", help="retrain a shipped NNDM from its recipe")
    p.add_argument("system", choices=(*_SYSTEM_NAMES, "unicycle"))
    p.add_argument(
        "--size",
        choices=UNICYCLE_SIZES,
        default=None,
        help=f"unicycle network size, layers x width: {', '.join(UNICYCLE_SIZES)} (default {UNICYCLE_SIZES[0]})",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output .npz (default: ./<name>.npz, e.g. ./unicycle-4x256.npz)")
    p.add_argument("--epochs", type=int, default=None, help="training epochs (default: the shipped recipe's)")
    p.add_argument("--samples", type=int, default=None, help="training samples (default: the shipped recipe's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``milpreach`` command; returns the exit code."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
