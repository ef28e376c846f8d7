"""The `milpreach` command: each subcommand run in-process through `main`."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from milpreach.cli import build_parser, main
from milpreach.core.network import ReLUNetwork


def test_verify_shipped_pendulum_is_sound(capsys):
    code = main(["verify", "pendulum", "--steps", "2", "--samples", "500", "--methods", "per-step", "recursion"])
    out = capsys.readouterr().out
    assert code == 0
    assert "| recursion | 2 | yes |" in out
    assert "sound: every sample inside every box" in out


def test_verify_npz_model_with_state_dim(tmp_path, capsys):
    rng = np.random.default_rng(3)
    net = ReLUNetwork([rng.normal(size=(6, 3)), rng.normal(size=(2, 6))], [rng.normal(size=6), np.zeros(2)])
    path = tmp_path / "f.npz"
    net.save(path)
    code = main(["verify", str(path), "--state-dim", "2", "--steps", "3", "--samples", "300", "--x0", "0.1,0.2"])
    assert code == 0
    assert "unrolled" in capsys.readouterr().out


def test_verify_nnet_model(tmp_path, capsys):
    rng = np.random.default_rng(4)
    net = ReLUNetwork([rng.normal(size=(6, 3)), rng.normal(size=(2, 6))], [rng.normal(size=6), np.zeros(2)])
    path = tmp_path / "f.nnet"
    net.to_nnet(path)
    code = main(["verify", str(path), "--state-dim", "2", "--steps", "2", "--samples", "200", "--methods", "ibp"])
    assert code == 0
    assert "sound: every sample inside every box" in capsys.readouterr().out


def test_vnnlib_writes_the_competition_result(tmp_path, capsys):
    net = ReLUNetwork([np.array([[1.0], [-1.0]]), np.array([[1.0, 1.0]])], [np.zeros(2), np.zeros(1)])  # |x|
    net.to_nnet(tmp_path / "abs.nnet")
    box = "(declare-const X_0 Real)\n(declare-const Y_0 Real)\n(assert (>= X_0 -1))\n(assert (<= X_0 1))\n"
    (tmp_path / "safe.vnnlib").write_text(box + "(assert (>= Y_0 1.5))\n")
    (tmp_path / "unsafe.vnnlib").write_text(box + "(assert (>= Y_0 0.5))\n")
    out = tmp_path / "result.txt"
    assert main(["vnnlib", str(tmp_path / "abs.nnet"), str(tmp_path / "safe.vnnlib"), "--out", str(out)]) == 0
    assert out.read_text() == "unsat\n"
    assert "holds (unsat)" in capsys.readouterr().out
    safe = str(tmp_path / "safe.vnnlib")
    assert main(["vnnlib", str(tmp_path / "abs.nnet"), safe, "--method", "milp"]) == 0
    code = main(
        ["vnnlib", str(tmp_path / "abs.nnet"), str(tmp_path / "unsafe.vnnlib"), "--out", str(out), "--timeout", "10"]
    )
    assert code == 1
    lines = out.read_text().splitlines()
    assert lines[0] == "sat" and lines[1].startswith("((X_0 ") and lines[-1].startswith(" (Y_0 ")
    x = float(lines[1].split()[1].rstrip(")"))
    assert abs(x) >= 0.5 and -1 <= x <= 1


def test_vnnlib_bad_net_suffix_is_a_clear_exit():
    with pytest.raises(SystemExit, match=re.escape("NET must be a .npz, .onnx or .nnet file; got 'net.pt'.")):
        main(["vnnlib", "net.pt", "p.vnnlib"])


def test_compare_reports_exact_hull_inside_relaxed_boxes(capsys):
    code = main(["compare", "pendulum", "--steps", "2", "--eps", "0.5", "--methods", "recursion"])
    out = capsys.readouterr().out
    assert code == 0
    assert "exact hull: every MILP closed" in out
    rows = [line.split() for line in out.splitlines() if line.startswith("recursion")]
    assert len(rows) == 2
    assert all(float(r[2]) >= 1.0 - 1e-9 and r[3] == "yes" for r in rows)


def test_bad_model_name_is_a_clear_exit(capsys):
    with pytest.raises(
        SystemExit, match=re.escape("MODEL must be pendulum or dubins, or a .npz, .onnx or .nnet file; got 'cart'")
    ):
        main(["verify", "cart"])


def test_x0_of_the_wrong_size_is_a_clear_exit():
    with pytest.raises(SystemExit, match=r"--x0 has 3 values; expected 2 \(the state dimension\)\."):
        main(["verify", "pendulum", "--x0", "0,0,0"])


def test_train_writes_a_loadable_model(tmp_path, capsys):
    out = tmp_path / "pend.npz"
    code = main(["train", "pendulum", "--epochs", "2", "--samples", "512", "--out", str(out), "--no-progress"])
    assert code == 0
    net = ReLUNetwork.load(out)
    assert net.widths == (3, 32, 32, 2)
    assert f"wrote {out}" in capsys.readouterr().out


def test_every_subcommand_has_help():
    parser = build_parser()
    for command in ("reproduce", "verify", "compare", "train", "vnnlib"):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([command, "--help"])
        assert exc.value.code == 0


@pytest.mark.parametrize("module", ["milpreach.cli", "milpreach"])
def test_module_entry_points_run(module):
    done = subprocess.run(
        [sys.executable, "-m", module, "--help"], capture_output=True, text=True, check=False, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "reproduce" in done.stdout
