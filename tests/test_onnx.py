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
        "Gemm, MatMul, Add, Relu, Flatten, Identity, Constant."
    )
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        ReLUNetwork.from_onnx(path)


def test_unnamed_unsupported_op(tmp_path: Path) -> None:
    path = save_model(tmp_path, [helper.make_node("Tanh", ["x"], ["y"])], {}, ["batch", 2], ["batch", 2])
    with pytest.raises(UnsupportedLayerError, match=re.escape("ONNX node 0 (unnamed, Tanh) is not supported")):
        load_onnx_ops(path)


def test_trans_a_is_refused(tmp_path: Path) -> None:
    nodes = [helper.make_node("Gemm", ["x", "W"], ["y"], name="fc", transA=1)]
    path = save_model(tmp_path, nodes, {"W": np.ones((2, 2))}, [2, "batch"], ["batch", 2])
    msg = "ONNX node 0 ('fc', Gemm) has transA=1; from_onnx supports Gemm with transA=0 only."
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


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


def test_left_matmul_of_a_batch_is_refused(tmp_path: Path) -> None:
    nodes = [helper.make_node("MatMul", ["M", "x"], ["y"], name="mm")]
    path = save_model(tmp_path, nodes, {"M": np.ones((2, 2))}, [2, 2], [2, 2])
    msg = "ONNX node 0 ('mm', MatMul): a constant on the left of MatMul (M @ x) is a linear layer only for a 1-D input"
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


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
    msg = "ONNX node 0 ('fc', Gemm): the bias C has shape (3,); expected (), (1,), (2,) or (1, 2)"
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


def test_output_relu_is_refused_by_the_network(tmp_path: Path) -> None:
    nodes = [helper.make_node("Gemm", ["x", "W"], ["h"], transB=1), helper.make_node("Relu", ["h"], ["y"])]
    path = save_model(tmp_path, nodes, {"W": np.eye(2)}, ["batch", 2], ["batch", 2])
    with pytest.raises(UnsupportedLayerError, match=re.escape("the network must end with a Linear layer")):
        ReLUNetwork.from_onnx(path)


def test_flatten_axis_must_be_one(tmp_path: Path) -> None:
    nodes = [helper.make_node("Flatten", ["x"], ["y"], name="flat", axis=2)]
    path = save_model(tmp_path, nodes, {}, ["batch", 2, 3], ["batch", 6])
    msg = "ONNX node 0 ('flat', Flatten) has axis=2; from_onnx supports Flatten with axis=1."
    with pytest.raises(UnsupportedLayerError, match=re.escape(msg)):
        load_onnx_ops(path)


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
