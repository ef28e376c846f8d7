"""Tests of ONNX import: graphs built with onnx.helper, checked against onnxruntime."""

from __future__ import annotations

import itertools
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from milpreach.core.errors import MissingDependencyError, ShapeError, UnsupportedLayerError, ValidationError  # noqa: E402
from milpreach.core.network import ReLUNetwork  # noqa: E402
from milpreach.core.onnx_reader import load_onnx_ops  # noqa: E402

RNG = np.random.default_rng(0)


def save_model(
    tmp_path: Path,
    nodes: list,
    inits: dict[str, np.ndarray],
    in_shape: list,
    out_shape: list,
    *,
    dtype: int = TensorProto.DOUBLE,
    extra_inputs: list | None = None,
) -> Path:
    """Build, check and save a one-input, one-output model whose input is `x` and output `y`."""
    X = helper.make_tensor_value_info("x", dtype, in_shape)
    Y = helper.make_tensor_value_info("y", dtype, out_shape)
    graph = helper.make_graph(
        nodes,
        "g",
        [X, *(extra_inputs or [])],
        [Y],
        initializer=[numpy_helper.from_array(a, name) for name, a in inits.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8  # onnxruntime reads IR 8 on every version we support
    onnx.checker.check_model(model)
    path = tmp_path / "model.onnx"
    onnx.save(model, str(path))
    return path


def run_ort(path: Path, X: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(None, {"x": X})[0]


def mlp_weights(sizes: tuple[int, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(RNG.normal(size=(o, i)), RNG.normal(size=o)) for i, o in itertools.pairwise(sizes)]


# ====================================================================== Gemm
@pytest.mark.parametrize("trans_b", [0, 1])
@pytest.mark.parametrize("bias_shape", ["vector", "row", "scalar", "none"])
def test_gemm_variants_match_onnxruntime(tmp_path: Path, trans_b: int, bias_shape: str) -> None:
    (W1, b1), (W2, b2) = mlp_weights((3, 6, 2))
    B1 = W1 if trans_b else W1.T
    C = {"vector": b1, "row": b1[None, :], "scalar": np.array(0.7), "none": None}[bias_shape]
    inits = {"B1": B1, "W2": W2, "b2": b2}
    gemm_inputs = ["x", "B1"]
    if C is not None:
        inits["C1"] = C
        gemm_inputs.append("C1")
    nodes = [
        helper.make_node("Gemm", gemm_inputs, ["h"], name="fc1", transB=trans_b, alpha=0.5, beta=2.0),
        helper.make_node("Relu", ["h"], ["r"], name="act"),
        helper.make_node("Gemm", ["r", "W2", "b2"], ["y"], name="fc2", transB=1),
    ]
    path = save_model(tmp_path, nodes, inits, ["batch", 3], ["batch", 2])
    net = ReLUNetwork.from_onnx(path)
    assert net.widths == (3, 6, 2)
    X = RNG.normal(size=(50, 3))
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-12, atol=1e-12)


def test_gemm_alpha_beta_are_folded(tmp_path: Path) -> None:
    W = np.array([[1.0, 2.0], [3.0, 4.0]])
    b = np.array([1.0, -1.0])
    nodes = [helper.make_node("Gemm", ["x", "W", "b"], ["y"], transB=1, alpha=3.0, beta=0.5)]
    path = save_model(tmp_path, nodes, {"W": W, "b": b}, ["batch", 2], ["batch", 2])
    ((kind, Wl, bl),) = load_onnx_ops(path)
    assert kind == "linear"
    np.testing.assert_array_equal(Wl, 3.0 * W)
    np.testing.assert_array_equal(bl, 0.5 * b)


def test_float32_model(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((4, 8, 3))
    inits = {k: v.astype(np.float32) for k, v in {"W1": W1, "b1": b1, "W2": W2, "b2": b2}.items()}
    nodes = [
        helper.make_node("Gemm", ["x", "W1", "b1"], ["h"], transB=1),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("Gemm", ["r", "W2", "b2"], ["y"], transB=1),
    ]
    path = save_model(tmp_path, nodes, inits, ["batch", 4], ["batch", 3], dtype=TensorProto.FLOAT)
    net = ReLUNetwork.from_onnx(path)
    assert net.weights[0].dtype == np.float64
    X = RNG.normal(size=(20, 4)).astype(np.float32)
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-5, atol=1e-5)


# ====================================================================== MatMul + Add
def test_matmul_add_weight_on_the_right(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((3, 5, 2))
    nodes = [
        helper.make_node("MatMul", ["x", "M1"], ["m1"]),
        helper.make_node("Add", ["m1", "c1"], ["h"]),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("MatMul", ["r", "M2"], ["m2"]),
        helper.make_node("Add", ["c2", "m2"], ["y"]),  # the bias may come first
    ]
    path = save_model(tmp_path, nodes, {"M1": W1.T, "c1": b1, "M2": W2.T, "c2": b2}, ["batch", 3], ["batch", 2])
    ops = load_onnx_ops(path)
    assert [k for k, _, _ in ops] == ["linear", "relu", "linear"]
    net = ReLUNetwork.from_onnx(path)
    X = RNG.normal(size=(40, 3))
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-12, atol=1e-12)


def test_matmul_weight_on_the_left_of_a_vector(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((3, 4, 2))
    nodes = [
        helper.make_node("MatMul", ["W1", "x"], ["m1"]),
        helper.make_node("Add", ["m1", "b1"], ["h"]),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("MatMul", ["W2", "r"], ["m2"]),
        helper.make_node("Add", ["m2", "b2"], ["y"]),
    ]
    path = save_model(tmp_path, nodes, {"W1": W1, "b1": b1, "W2": W2, "b2": b2}, [3], [2])
    net = ReLUNetwork.from_onnx(path)
    x = RNG.normal(size=3)
    np.testing.assert_allclose(net.forward(x), run_ort(path, x), rtol=1e-12, atol=1e-12)


def test_matmul_without_bias_and_bias_on_the_input(tmp_path: Path) -> None:
    (W1, _), (W2, b2) = mlp_weights((2, 4, 1))
    shift = np.array([0.5, -1.0])
    nodes = [
        helper.make_node("Add", ["x", "shift"], ["xs"]),  # no layer before it: becomes an identity layer
        helper.make_node("MatMul", ["xs", "M1"], ["h"]),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("Gemm", ["r", "W2", "b2"], ["y"], transB=1),
    ]
    path = save_model(tmp_path, nodes, {"shift": shift, "M1": W1.T, "W2": W2, "b2": b2}, ["batch", 2], ["batch", 1])
    net = ReLUNetwork.from_onnx(path)
    X = RNG.normal(size=(30, 2))
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-12, atol=1e-12)


def test_consecutive_linear_layers_are_merged(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((3, 4, 2))
    nodes = [
        helper.make_node("Gemm", ["x", "W1", "b1"], ["h"], transB=1),
        helper.make_node("Gemm", ["h", "W2", "b2"], ["y"], transB=1),
    ]
    path = save_model(tmp_path, nodes, {"W1": W1, "b1": b1, "W2": W2, "b2": b2}, ["batch", 3], ["batch", 2])
    net = ReLUNetwork.from_onnx(path)
    assert net.n_layers == 1
    X = RNG.normal(size=(10, 3))
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-12, atol=1e-12)


# ====================================================================== Constant, Identity, Flatten
def test_constant_nodes_identity_and_flatten(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((6, 5, 2))
    nodes = [
        helper.make_node("Flatten", ["x"], ["f"], axis=1),  # (batch, 2, 3) -> (batch, 6)
        helper.make_node("Constant", [], ["W1"], value=numpy_helper.from_array(W1)),
        helper.make_node("Constant", [], ["b1"], value=numpy_helper.from_array(b1)),
        helper.make_node("Identity", ["W1"], ["W1_alias"]),
        helper.make_node("Gemm", ["f", "W1_alias", "b1"], ["h"], transB=1),
        helper.make_node("Identity", ["h"], ["h2"]),
        helper.make_node("Relu", ["h2"], ["r"]),
        helper.make_node("Constant", [], ["b2"], value=numpy_helper.from_array(b2)),
        helper.make_node("MatMul", ["r", "M2"], ["m"]),
        helper.make_node("Add", ["m", "b2"], ["y"]),
    ]
    path = save_model(tmp_path, nodes, {"M2": W2.T}, ["batch", 2, 3], ["batch", 2])
    net = ReLUNetwork.from_onnx(path)
    assert net.widths == (6, 5, 2)
    X = RNG.normal(size=(4, 2, 3))
    np.testing.assert_allclose(net.forward(X.reshape(4, 6)), run_ort(path, X), rtol=1e-12, atol=1e-12)


def test_float_list_constants(tmp_path: Path) -> None:
    W = RNG.normal(size=(2, 3)).astype(np.float32)
    nodes = [
        helper.make_node("Constant", [], ["b"], value_floats=[0.25, -0.5]),
        helper.make_node("Constant", [], ["s"], value_float=1.5),
        helper.make_node("Gemm", ["x", "W", "b"], ["h"], transB=1),
        helper.make_node("Add", ["h", "s"], ["y"]),  # a scalar bias broadcasts
    ]
    path = save_model(tmp_path, nodes, {"W": W}, ["batch", 3], ["batch", 2], dtype=TensorProto.FLOAT)
    ((_, Wl, bl),) = load_onnx_ops(path)
    np.testing.assert_array_equal(bl, [1.75, 1.0])
    X = RNG.normal(size=(5, 3)).astype(np.float32)
    np.testing.assert_allclose(X @ Wl.T + bl, run_ort(path, X), rtol=1e-5, atol=1e-5)


def test_flatten_of_a_3d_input_matches_onnxruntime(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((6, 5, 2))
    nodes = [
        helper.make_node("Flatten", ["x"], ["f"]),
        helper.make_node("Gemm", ["f", "W1", "b1"], ["h"], transB=1),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("Gemm", ["r", "W2", "b2"], ["y"], transB=1),
    ]
    path = save_model(tmp_path, nodes, {"W1": W1, "b1": b1, "W2": W2, "b2": b2}, ["batch", 2, 3], ["batch", 2])
    net = ReLUNetwork.from_onnx(path)
    X = RNG.normal(size=(7, 2, 3))
    np.testing.assert_allclose(net.forward(X.reshape(7, 6)), run_ort(path, X), rtol=1e-12, atol=1e-12)


# ====================================================================== torch export
def test_torch_sequential_export(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    seq = torch.nn.Sequential(
        torch.nn.Flatten(),
        torch.nn.Linear(3, 8),
        torch.nn.ReLU(),
        torch.nn.Linear(8, 8),
        torch.nn.ReLU(),
        torch.nn.Identity(),
        torch.nn.Linear(8, 2),
    )
    path = tmp_path / "torch.onnx"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter is deprecated
            torch.onnx.export(
                seq,
                (torch.zeros(1, 3),),
                str(path),
                dynamo=False,
                input_names=["x"],
                output_names=["y"],
                dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}},
            )
    except (ImportError, ModuleNotFoundError) as exc:
        pytest.skip(f"the TorchScript ONNX exporter (dynamo=False) is unavailable in this torch: {exc}")
    net = ReLUNetwork.from_onnx(path)
    assert net.widths == (3, 8, 8, 2)
    X = RNG.normal(size=(25, 3)).astype(np.float32)
    with torch.no_grad():
        expected = seq(torch.from_numpy(X)).numpy()
    np.testing.assert_allclose(net.forward(X), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-5, atol=1e-5)
    # the imported weights are torch's own, exactly
    np.testing.assert_array_equal(net.weights[0], seq[1].weight.detach().double().numpy())


# ====================================================================== as exported in the wild
def acas_like(tmp_path: Path, dtype: int = TensorProto.DOUBLE) -> tuple[Path, np.dtype]:
    """VNN-COMP style: a (1, 1, 1, 5) input, Sub/Div normalization, Flatten, MatMul + Add, output Mul/Add."""
    npdt = np.float64 if dtype == TensorProto.DOUBLE else np.float32
    (W1, b1), (W2, b2), (W3, b3) = mlp_weights((5, 8, 8, 3))
    inits = {
        "mean": np.array([0.1, -0.2, 0.3, 0.0, 0.5]).reshape(1, 1, 1, 5),
        "range": np.array([2.0, 3.0, 0.5, 1.0, 4.0]).reshape(1, 1, 1, 5),
        "M1": W1.T,
        "c1": b1,
        "M2": W2.T,
        "c2": b2,
        "M3": W3.T,
        "c3": b3,
        "out_scale": np.array(7.5),
        "out_mean": np.array([1.0, -1.0, 0.5]),
        "shape": np.array([1, 5], dtype=np.int64),
    }
    inits = {k: v if v.dtype == np.int64 else v.astype(npdt) for k, v in inits.items()}
    nodes = [
        helper.make_node("Sub", ["x", "mean"], ["n1"], name="center"),
        helper.make_node("Div", ["n1", "range"], ["n2"], name="scale"),
        helper.make_node("Reshape", ["n2", "shape"], ["f"], name="flat"),
        helper.make_node("MatMul", ["f", "M1"], ["m1"]),
        helper.make_node("Add", ["m1", "c1"], ["h1"]),
        helper.make_node("Relu", ["h1"], ["r1"]),
        helper.make_node("MatMul", ["r1", "M2"], ["m2"]),
        helper.make_node("Add", ["m2", "c2"], ["h2"]),
        helper.make_node("Relu", ["h2"], ["r2"]),
        helper.make_node("MatMul", ["r2", "M3"], ["m3"]),
        helper.make_node("Add", ["m3", "c3"], ["o1"]),
        helper.make_node("Mul", ["out_scale", "o1"], ["o2"]),
        helper.make_node("Add", ["o2", "out_mean"], ["y"]),
    ]
    return save_model(tmp_path, nodes, inits, [1, 1, 1, 5], [1, 3], dtype=dtype), npdt


@pytest.mark.parametrize("dtype", [TensorProto.DOUBLE, TensorProto.FLOAT])
def test_vnncomp_style_normalized_network(tmp_path: Path, dtype: int) -> None:
    path, npdt = acas_like(tmp_path, dtype)
    net = ReLUNetwork.from_onnx(path)
    assert net.widths == (5, 8, 8, 3)
    X = RNG.uniform(-1, 1, size=(40, 5))
    expected = np.concatenate([run_ort(path, x.reshape(1, 1, 1, 5).astype(npdt)) for x in X])
    tol = 1e-9 if npdt == np.float64 else 1e-5 * max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(net.forward(X.astype(npdt)), expected, rtol=tol, atol=tol)


def test_sub_of_the_input_and_squeeze_unsqueeze(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((3, 4, 2))
    nodes = [
        helper.make_node("Sub", ["offset", "x"], ["s"]),  # c - x
        helper.make_node("Squeeze", ["s", "ax01"], ["v"]),  # (1, 1, 3) -> (3,)
        helper.make_node("Unsqueeze", ["v", "ax0"], ["row"]),  # (3,) -> (1, 3)
        helper.make_node("Gemm", ["row", "W1", "b1"], ["h"], transB=1),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("Dropout", ["r"], ["d"]),
        helper.make_node("Gemm", ["d", "W2", "b2"], ["z"], transB=1),
        helper.make_node("Mul", ["z", "gain"], ["y"]),
    ]
    inits = {
        "offset": np.array([0.5, 1.0, -2.0]),
        "ax01": np.array([0, 1], dtype=np.int64),
        "ax0": np.array([0], dtype=np.int64),
        "W1": W1,
        "b1": b1,
        "W2": W2,
        "b2": b2,
        "gain": np.array([2.0, -0.5]),
    }
    path = save_model(tmp_path, nodes, inits, [1, 1, 3], [1, 2])
    net = ReLUNetwork.from_onnx(path)
    assert net.widths == (3, 4, 2)
    X = RNG.normal(size=(10, 3))
    expected = np.concatenate([run_ort(path, x.reshape(1, 1, 3)) for x in X])
    np.testing.assert_allclose(net.forward(X), expected, rtol=1e-12, atol=1e-12)


def test_batchnorm_after_gemm_is_folded(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((3, 4, 2))
    bn = {
        "s": RNG.uniform(0.5, 2, 4),
        "beta": RNG.normal(size=4),
        "mu": RNG.normal(size=4),
        "var": RNG.uniform(0.1, 2, 4),
    }
    nodes = [
        helper.make_node("Gemm", ["x", "W1", "b1"], ["h"], transB=1),
        helper.make_node("BatchNormalization", ["h", "s", "beta", "mu", "var"], ["n"], epsilon=1e-3),
        helper.make_node("Relu", ["n"], ["r"]),
        helper.make_node("Gemm", ["r", "W2", "b2"], ["y"], transB=1),
    ]
    path = save_model(tmp_path, nodes, {"W1": W1, "b1": b1, "W2": W2, "b2": b2, **bn}, ["batch", 3], ["batch", 2])
    net = ReLUNetwork.from_onnx(path)
    X = RNG.normal(size=(30, 3))
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-9, atol=1e-9)


def test_shape_gather_concat_reshape_of_a_view(tmp_path: Path) -> None:
    """``x.view(x.size(0), -1)`` as the TorchScript exporter writes it."""
    W = RNG.normal(size=(2, 6))
    nodes = [
        helper.make_node("Shape", ["x"], ["shp"]),
        helper.make_node("Gather", ["shp", "zero"], ["n"], axis=0),
        helper.make_node("Unsqueeze", ["n", "ax0"], ["n1"]),
        helper.make_node("Concat", ["n1", "minus1"], ["target"], axis=0),
        helper.make_node("Cast", ["target"], ["target64"], to=TensorProto.INT64),
        helper.make_node("Reshape", ["x", "target64"], ["f"]),
        helper.make_node("Gemm", ["f", "W"], ["y"], transB=1),
    ]
    inits = {
        "zero": np.array(0, dtype=np.int64),
        "ax0": np.array([0], dtype=np.int64),
        "minus1": np.array([-1], dtype=np.int64),
        "W": W,
    }
    path = save_model(tmp_path, nodes, inits, ["batch", 2, 3], ["batch", 2])
    net = ReLUNetwork.from_onnx(path)
    X = RNG.normal(size=(1, 2, 3))
    np.testing.assert_allclose(net.forward(X.reshape(1, 6)), run_ort(path, X), rtol=1e-12, atol=1e-12)


def test_torch_batchnorm_dropout_export(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    torch.manual_seed(1)
    seq = torch.nn.Sequential(
        torch.nn.Linear(4, 6), torch.nn.BatchNorm1d(6), torch.nn.ReLU(), torch.nn.Dropout(0.3), torch.nn.Linear(6, 2)
    )
    with torch.no_grad():  # non-trivial running statistics
        seq[1].running_mean.copy_(torch.randn(6))
        seq[1].running_var.copy_(torch.rand(6) + 0.5)
        seq[1].weight.copy_(torch.rand(6) + 0.5)
    seq.eval()
    path = tmp_path / "bn.onnx"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(seq, (torch.zeros(1, 4),), str(path), dynamo=False, input_names=["x"], output_names=["y"])
    except (ImportError, ModuleNotFoundError) as exc:
        pytest.skip(f"the TorchScript ONNX exporter (dynamo=False) is unavailable in this torch: {exc}")
    net = ReLUNetwork.from_onnx(path)
    assert net.widths == (4, 6, 2)
    X = RNG.normal(size=(1, 4)).astype(np.float32)
    np.testing.assert_allclose(net.forward(X), run_ort(path, X), rtol=1e-5, atol=1e-5)


# ====================================================================== errors
def test_unsupported_op_names_node_and_type(tmp_path: Path) -> None:
    (W1, b1), _ = mlp_weights((2, 3, 1))
    nodes = [
        helper.make_node("Gemm", ["x", "W1", "b1"], ["h"], transB=1, name="fc1"),
        helper.make_node("Sigmoid", ["h"], ["y"], name="act"),
    ]
    path = save_model(tmp_path, nodes, {"W1": W1, "b1": b1}, ["batch", 2], ["batch", 3])
    msg = (
        "ONNX node 1 ('act', Sigmoid) is not supported; from_onnx accepts "
        "Gemm, MatMul, Add, Sub, Mul, Div, Relu, BatchNormalization, Flatten, Reshape, Squeeze, Unsqueeze, "
        "Dropout, Identity, Constant, Shape, Gather, Concat, Cast."
    )
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        ReLUNetwork.from_onnx(path)


def test_unnamed_unsupported_op(tmp_path: Path) -> None:
    path = save_model(tmp_path, [helper.make_node("Tanh", ["x"], ["y"])], {}, ["batch", 2], ["batch", 2])
    with pytest.raises(UnsupportedLayerError, match=re.escape("ONNX node 0 (unnamed, Tanh) is not supported")):
        load_onnx_ops(path)


def test_trans_a_of_a_column_input(tmp_path: Path) -> None:
    (W1, b1), (W2, b2) = mlp_weights((3, 4, 2))
    nodes = [  # x is a column (3, batch): transA makes it a row
        helper.make_node("Gemm", ["x", "W1", "b1"], ["h"], name="fc", transA=1, transB=1, alpha=0.5),
        helper.make_node("Relu", ["h"], ["r"]),
        helper.make_node("Gemm", ["r", "W2", "b2"], ["y"], transB=1),
    ]
    path = save_model(tmp_path, nodes, {"W1": W1, "b1": b1, "W2": W2, "b2": b2}, [3, "batch"], ["batch", 2])
    net = ReLUNetwork.from_onnx(path)
    x = RNG.normal(size=3)
    np.testing.assert_allclose(net.forward(x), run_ort(path, x[:, None])[0], rtol=1e-12, atol=1e-12)


def test_residual_graph_is_not_a_chain(tmp_path: Path) -> None:
    nodes = [
        helper.make_node("Gemm", ["x", "W"], ["h"], name="fc", transB=1),
        helper.make_node("Relu", ["h"], ["r"], name="act"),
        helper.make_node("Add", ["r", "x"], ["y"], name="skip"),
    ]
    path = save_model(tmp_path, nodes, {"W": np.eye(2)}, ["batch", 2], ["batch", 2])
    msg = (
        "ONNX node 2 ('skip', Add) consumes 'x', which is neither the output of the previous node "
        "nor a constant; from_onnx reads sequential chains only."
    )
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_left_matmul_of_a_matrix_input(tmp_path: Path) -> None:
    M = RNG.normal(size=(3, 2))
    nodes = [helper.make_node("MatMul", ["M", "x"], ["y"], name="mm")]  # (3, 2) @ (2, 4): 8 inputs, 12 outputs
    path = save_model(tmp_path, nodes, {"M": M}, [2, 4], [3, 4])
    net = ReLUNetwork.from_onnx(path)
    X = RNG.normal(size=(2, 4))
    np.testing.assert_allclose(net.forward(X.reshape(-1)), run_ort(path, X).reshape(-1), rtol=1e-12, atol=1e-12)


def test_two_graph_inputs_are_refused(tmp_path: Path) -> None:
    z = helper.make_tensor_value_info("z", TensorProto.DOUBLE, ["batch", 2])
    nodes = [helper.make_node("Relu", ["x"], ["y"])]
    path = save_model(tmp_path, nodes, {}, ["batch", 2], ["batch", 2], extra_inputs=[z])
    msg = "the ONNX graph has 2 non-constant inputs ('x', 'z'); from_onnx needs exactly one."
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_width_mismatch_is_named(tmp_path: Path) -> None:
    nodes = [helper.make_node("Gemm", ["x", "W"], ["y"], name="fc", transB=1)]
    path = save_model(tmp_path, nodes, {"W": np.ones((2, 3))}, ["batch", 4], ["batch", 2])
    msg = "ONNX node 0 ('fc', Gemm) takes 3 inputs but follows a tensor of width 4."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_bias_shape_is_checked(tmp_path: Path) -> None:
    nodes = [helper.make_node("Gemm", ["x", "W", "C"], ["y"], name="fc", transB=1)]
    path = save_model(tmp_path, nodes, {"W": np.ones((2, 3)), "C": np.ones(3)}, ["batch", 3], ["batch", 2])
    msg = (
        "ONNX node 0 ('fc', Gemm): the bias C has shape (3,); expected a shape that broadcasts to the output "
        "shape (1, 2)."
    )
    with pytest.raises(ShapeError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_output_relu_is_refused_by_the_network(tmp_path: Path) -> None:
    nodes = [helper.make_node("Gemm", ["x", "W"], ["h"], transB=1), helper.make_node("Relu", ["h"], ["y"])]
    path = save_model(tmp_path, nodes, {"W": np.eye(2)}, ["batch", 2], ["batch", 2])
    with pytest.raises(UnsupportedLayerError, match=re.escape("the network must end with a Linear layer")):
        ReLUNetwork.from_onnx(path)


def test_flatten_of_any_axis_keeps_the_c_order(tmp_path: Path) -> None:
    W = RNG.normal(size=(2, 3))
    nodes = [
        helper.make_node("Flatten", ["x"], ["f"], name="flat", axis=2),  # (1, 2, 3) -> (2, 3)
        helper.make_node("Gemm", ["f", "W"], ["y"], transB=1),  # (2, 3) @ (3, 2) -> (2, 2)
    ]
    path = save_model(tmp_path, nodes, {"W": W}, [1, 2, 3], [2, 2])
    net = ReLUNetwork.from_onnx(path)
    X = RNG.normal(size=(1, 2, 3))
    np.testing.assert_allclose(net.forward(X.reshape(-1)), run_ort(path, X).reshape(-1), rtol=1e-12, atol=1e-12)


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.onnx"
    with pytest.raises(FileNotFoundError, match=re.escape(f"`path` {str(missing)!r} does not exist.")):
        ReLUNetwork.from_onnx(missing)


def test_not_an_onnx_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00\x01 definitely not protobuf \xff\xfe")
    with pytest.raises(ValidationError, match=re.escape(f"`path` {str(bad)!r} is not a readable ONNX model")):
        load_onnx_ops(bad)


def test_missing_onnx_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "onnx", None)  # makes `import onnx` raise ImportError
    msg = "reading ONNX files needs the optional `onnx` package: pip install milpreach[onnx]"
    with pytest.raises(MissingDependencyError, match=re.escape(msg)):
        ReLUNetwork.from_onnx(tmp_path / "any.onnx")


def test_division_by_the_network_is_refused(tmp_path: Path) -> None:
    nodes = [helper.make_node("Div", ["one", "x"], ["y"], name="inv")]
    path = save_model(tmp_path, nodes, {"one": np.ones(2)}, ["batch", 2], ["batch", 2])
    msg = "ONNX node 0 ('inv', Div): a division by the network's tensor is not affine."
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_batchnorm_in_training_mode_is_refused(tmp_path: Path) -> None:
    ones = np.ones(2)
    inits = {"s": ones, "b": ones, "m": ones, "v": ones}
    nodes = [helper.make_node("BatchNormalization", ["x", "s", "b", "m", "v"], ["y"], name="bn", training_mode=1)]
    path = save_model(tmp_path, nodes, inits, ["batch", 2], ["batch", 2])
    msg = "ONNX node 0 ('bn', BatchNormalization) has training_mode=1; from_onnx reads inference graphs only."
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_dropout_in_training_mode_is_refused(tmp_path: Path) -> None:
    nodes = [helper.make_node("Dropout", ["x", "", "train"], ["y"], name="drop")]
    path = save_model(tmp_path, nodes, {"train": np.array(True)}, ["batch", 2], ["batch", 2])
    msg = "ONNX node 0 ('drop', Dropout) has training_mode=True; from_onnx reads inference graphs only."
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_an_input_without_a_shape_is_refused(tmp_path: Path) -> None:
    X = helper.make_tensor_value_info("x", TensorProto.DOUBLE, None)
    Y = helper.make_tensor_value_info("y", TensorProto.DOUBLE, None)
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [X], [Y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    path = tmp_path / "noshape.onnx"
    onnx.save(model, str(path))
    msg = "the ONNX graph input 'x' declares no shape; from_onnx needs its rank and sizes"
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_shape_ops_on_network_values_are_refused(tmp_path: Path) -> None:
    nodes = [helper.make_node("Cast", ["x"], ["y"], name="cast", to=TensorProto.FLOAT)]
    path = save_model(tmp_path, nodes, {}, ["batch", 2], ["batch", 2])
    msg = "ONNX node 0 ('cast', Cast): Cast is supported on constants and shapes only, not on the network's values."
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_gemm_needs_a_matrix_input(tmp_path: Path) -> None:
    nodes = [helper.make_node("Gemm", ["x", "W"], ["y"], name="fc", transB=1)]
    path = save_model(tmp_path, nodes, {"W": np.ones((2, 3))}, [1, 1, 3], [1, 2])
    msg = "ONNX node 0 ('fc', Gemm): Gemm needs a 2-D input; the previous tensor has shape (1, 1, 3)."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        load_onnx_ops(path)
