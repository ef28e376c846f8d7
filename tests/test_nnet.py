"""Tests of the NNet reader and writer: folding, round trips, malformed files."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nnet import read_nnet, write_nnet
from milpreach.core.sets import Box

# A 2-2-1 network, hand-checkable:
#   x_hat = (x - [1, 2]) / [2, 4]
#   h = relu([[1, 0], [1, -1]] x_hat + [0, 1])
#   y = 10 * ([1, 2] h + 0.5) + 3
TINY = """\
// a tiny network
// second header line
2,2,1,2,
2,2,1,
0,
-1.0,-2.0,
3.0,6.0,
1.0,2.0,3.0,
2.0,4.0,10.0,
1.0,0.0,
1.0,-1.0,
0.0,
1.0,
1.0,2.0,
0.5,
"""


def nnet_function(x: np.ndarray) -> np.ndarray:
    """The NNet semantics of TINY, clipping included."""
    xc = np.clip(x, [-1.0, -2.0], [3.0, 6.0])
    xh = (xc - [1.0, 2.0]) / [2.0, 4.0]
    h = np.maximum(xh @ np.array([[1.0, 0.0], [1.0, -1.0]]).T + [0.0, 1.0], 0.0)
    return 10.0 * (h @ [1.0, 2.0] + 0.5) + 3.0


def write(tmp_path: Path, text: str, name: str = "net.nnet") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_normalization_is_folded(tmp_path: Path) -> None:
    path = write(tmp_path, TINY)
    f = read_nnet(path)
    assert f.network.widths == (2, 2, 1)
    np.testing.assert_array_equal(f.input_box.lower, [-1.0, -2.0])
    np.testing.assert_array_equal(f.input_box.upper, [3.0, 6.0])
    np.testing.assert_array_equal(f.means, [1.0, 2.0, 3.0])
    X = f.input_box.sample(200, np.random.default_rng(0))
    np.testing.assert_allclose(f.network.forward(X), nnet_function(X)[:, None], rtol=1e-12, atol=1e-12)
    # by hand at x = (3, 2): x_hat = (1, 0), h = (1, 2), y = 10 * (1 + 4 + 0.5) + 3
    np.testing.assert_allclose(ReLUNetwork.from_nnet(path).forward([3.0, 2.0]), [58.0])


def test_round_trip_is_the_same_function(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    net = ReLUNetwork(
        [rng.normal(size=(5, 3)), rng.normal(size=(4, 5)), rng.normal(size=(2, 4))],
        [rng.normal(size=5), rng.normal(size=4), rng.normal(size=2)],
    )
    box = Box([-1.0, 0.0, 2.0], [1.0, 0.5, 3.0])
    path = tmp_path / "rt.nnet"
    net.to_nnet(path, box)
    back = read_nnet(path)
    for W, V in zip(net.weights, back.network.weights, strict=True):
        np.testing.assert_array_equal(W, V)  # repr precision: bit for bit
    for b, c in zip(net.biases, back.network.biases, strict=True):
        np.testing.assert_array_equal(b, c)
    np.testing.assert_array_equal(back.input_box.lower, box.lower)
    np.testing.assert_array_equal(back.input_box.upper, box.upper)
    # a folded file written back and read again is the same function too
    folded = read_nnet(write(tmp_path, TINY, "tiny.nnet"))
    write_nnet(folded.network, tmp_path / "again.nnet", folded.input_box)
    again = read_nnet(tmp_path / "again.nnet")
    X = folded.input_box.sample(50, np.random.default_rng(2))
    np.testing.assert_allclose(again.network.forward(X), folded.network.forward(X), rtol=0, atol=0)


def test_default_box_is_unbounded(tmp_path: Path) -> None:
    net = ReLUNetwork([np.eye(2)], [np.zeros(2)])
    net.to_nnet(tmp_path / "id.nnet")
    box = read_nnet(tmp_path / "id.nnet").input_box
    assert np.all(box.upper == np.finfo(np.float64).max)


def lines_of(text: str) -> list[str]:
    return text.splitlines()


def replace_line(number: int, new: str | None) -> str:
    lines = lines_of(TINY)
    if new is None:
        del lines[number - 1]
    else:
        lines[number - 1] = new
    return "\n".join(lines) + "\n"


def test_truncated_file_names_the_file_and_line(tmp_path: Path) -> None:
    path = write(tmp_path, "\n".join(lines_of(TINY)[:12]) + "\n")
    msg = f"NNet file {str(path)!r} ends at line 12; expected bias 1 of layer 0 next (truncated file?)."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        read_nnet(path)


def test_non_numbers_are_named(tmp_path: Path) -> None:
    path = write(tmp_path, replace_line(10, "1.0,abc,"))
    msg = (
        f"NNet file {str(path)!r}, line 10: row 0 of the weights of layer 0 must be comma-separated numbers; "
        "got '1.0,abc,'."
    )
    with pytest.raises(ValidationError, match=re.escape(msg)):
        read_nnet(path)


def test_wrong_row_length_is_named(tmp_path: Path) -> None:
    path = write(tmp_path, replace_line(11, "1.0,-1.0,2.0,"))
    msg = f"NNet file {str(path)!r}, line 11: row 1 of the weights of layer 0 has 3 values; expected 2."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        read_nnet(path)


def test_non_finite_weights_are_refused(tmp_path: Path) -> None:
    path = write(tmp_path, replace_line(14, "nan,2.0,"))
    msg = f"NNet file {str(path)!r}, line 14: row 0 of the weights of layer 1 must be finite; got 'nan,2.0,'."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        read_nnet(path)


def test_layer_sizes_must_match_the_header(tmp_path: Path) -> None:
    path = write(tmp_path, replace_line(4, "3,2,1,"))
    msg = (
        f"NNet file {str(path)!r}, line 4: the layer sizes start at 3 and end at 1; expected inputSize 2 and "
        "outputSize 1."
    )
    with pytest.raises(ShapeError, match=re.escape(msg)):
        read_nnet(path)


def test_zero_range_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, replace_line(9, "2.0,0.0,10.0,"))
    msg = f"NNet file {str(path)!r}, line 9: the ranges must be nonzero (they divide); got [2.0, 0.0, 10.0]."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        read_nnet(path)


def test_trailing_content_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, TINY + "1.0,\n")
    msg = f"NNet file {str(path)!r}, line 16: unexpected content after the last layer: '1.0,'."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        read_nnet(path)


def test_header_counts_must_be_integers(tmp_path: Path) -> None:
    path = write(tmp_path, replace_line(3, "2.5,2,1,2,"))
    msg = f"NNet file {str(path)!r}, line 3: numLayers, inputSize and outputSize must be positive integers"
    with pytest.raises(ValidationError, match=re.escape(msg)):
        read_nnet(path)


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.nnet"
    with pytest.raises(FileNotFoundError, match=re.escape(f"`path` {str(missing)!r} does not exist.")):
        ReLUNetwork.from_nnet(missing)


def test_write_checks_the_box(tmp_path: Path) -> None:
    net = ReLUNetwork([np.eye(2)], [np.zeros(2)])
    with pytest.raises(ShapeError, match=re.escape("`input_box` must be a single Box of dimension 2; got")):
        net.to_nnet(tmp_path / "x.nnet", Box([0.0], [1.0]))
