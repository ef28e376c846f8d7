"""Tutorial 6: verify a network you downloaded: ONNX or NNet in, a VNN-LIB property, the verdict.

There is no network access here, so the script first writes the "downloaded" files: a
VNN-COMP-style ONNX model (a (1, 1, 1, 2) input normalized by Sub and Div, MatMul + Add
layers) and the same network as NNet. Run it from any directory; it writes
``controller.onnx``, ``controller.nnet``, two ``.vnnlib`` files, ``result.txt`` and
``06_counterexample.png``.
"""

# --8<-- [start:files]
import matplotlib.pyplot as plt
import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

import milpreach as mr

# A small 2-16-16-2 ReLU network with input normalization, written as the VNN-COMP
# benchmarks write theirs (float32, a 4-D input, Sub/Div on the input).
rng = np.random.default_rng(6)
W1, W2, W3 = rng.normal(size=(16, 2)), rng.normal(size=(16, 16)) / 4, rng.normal(size=(2, 16)) / 4
b1, b2, b3 = rng.normal(size=16) * 0.3, rng.normal(size=16) * 0.3, np.zeros(2)
consts = {
    "mean": np.array([0.5, -0.5]).reshape(1, 1, 1, 2),
    "range": np.array([2.0, 2.0]).reshape(1, 1, 1, 2),
    "shape": np.array([1, 2]),
    "M1": W1.T, "c1": b1, "M2": W2.T, "c2": b2, "M3": W3.T, "c3": b3,
}
nodes = [
    helper.make_node("Sub", ["x", "mean"], ["xc"]),
    helper.make_node("Div", ["xc", "range"], ["xn"]),
    helper.make_node("Reshape", ["xn", "shape"], ["f"]),
    helper.make_node("MatMul", ["f", "M1"], ["m1"]), helper.make_node("Add", ["m1", "c1"], ["h1"]),
    helper.make_node("Relu", ["h1"], ["r1"]),
    helper.make_node("MatMul", ["r1", "M2"], ["m2"]), helper.make_node("Add", ["m2", "c2"], ["h2"]),
    helper.make_node("Relu", ["h2"], ["r2"]),
    helper.make_node("MatMul", ["r2", "M3"], ["m3"]), helper.make_node("Add", ["m3", "c3"], ["y"]),
]
inits = [numpy_helper.from_array(v if k == "shape" else v.astype(np.float32), k) for k, v in consts.items()]
graph = helper.make_graph(
    nodes,
    "controller",
    [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 1, 2])],
    [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])],
    initializer=inits,
)
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
model.ir_version = 8
onnx.save(model, "controller.onnx")

# The property, as a .vnnlib file: it asserts the UNSAFE region. For inputs in
# [-1, 1] x [-1, 1], output 1 must stay more than 0.4 below output 0.
declare = "(declare-const X_0 Real)\n(declare-const X_1 Real)\n(declare-const Y_0 Real)\n(declare-const Y_1 Real)\n"
box = "(assert (>= X_0 -1))\n(assert (<= X_0 1))\n(assert (>= X_1 -1))\n(assert (<= X_1 1))\n"
with open("margin.vnnlib", "w") as f:
    f.write(declare + box + "(assert (>= (- Y_1 Y_0) -0.4))\n")
# --8<-- [end:files]

# --8<-- [start:load]
net = mr.ReLUNetwork.from_onnx("controller.onnx")  # Sub/Div/Reshape folded into the weights
print(net)
# The same network as NNet (ACAS Xu's format); its normalization rows are folded too.
net.to_nnet("controller.nnet", mr.Box([-1.0, -1.0], [1.0, 1.0]))
same = mr.ReLUNetwork.from_nnet("controller.nnet")
print("NNet round trip exact:", all(np.array_equal(a, b) for a, b in zip(net.weights, same.weights, strict=True)))
# --8<-- [end:load]

# --8<-- [start:verify]
result = mr.verify_property(net, "margin.vnnlib", timeout=60)
print(result.verdict, f"({result.vnncomp}) by {result.method} in {result.time:.3f} s")
with open("result.txt", "w") as f:
    f.write(result.result_text())  # the competition's result file
print(result.result_text())
# --8<-- [end:verify]

# --8<-- [start:tighter]
# A property that holds: the margin never exceeds what the exact MILP says it can reach.
# CROWN cannot show it; the branch and bound (or, on request, the MILP) decides.
enc = mr.encode_network(net, mr.Box([-1.0, -1.0], [1.0, 1.0]))
best = enc.to_highs().solve(enc.output_objective([-1.0, 1.0]), sense="max")
print(f"largest Y_1 - Y_0 on the box: {best.objective:.4f}")
with open("margin_safe.vnnlib", "w") as f:
    f.write(declare + box + f"(assert (>= (- Y_1 Y_0) {best.objective + 0.01}))\n")
safe = mr.verify_property(net, "margin_safe.vnnlib", timeout=60)  # method="bab", the default
print(safe.verdict, f"({safe.vnncomp}) by {safe.method} in {safe.time:.3f} s")
milp = mr.verify_property(net, "margin_safe.vnnlib", timeout=60, method="milp")
print(milp.verdict, f"({milp.vnncomp}) by {milp.method} in {milp.time:.3f} s")
# --8<-- [end:tighter]

# --8<-- [start:plot]
g = np.linspace(-1, 1, 201)
G0, G1 = np.meshgrid(g, g)
Y = net.forward(np.column_stack([G0.ravel(), G1.ravel()]))
margin = (Y[:, 1] - Y[:, 0]).reshape(G0.shape)
fig, ax = plt.subplots(figsize=(5.5, 4.5))
cs = ax.contourf(G0, G1, margin, levels=20, cmap="viridis")
ax.contour(G0, G1, margin, levels=[-0.4], colors="white", linewidths=1.5)
fig.colorbar(cs, label="Y_1 - Y_0")
if result.counterexample is not None:
    x, y = result.counterexample
    ax.plot(*x, "r*", markersize=14, label=f"counterexample: Y_1 - Y_0 = {y[1] - y[0]:.2f}")
    ax.legend(loc="upper left")
ax.set(xlabel="X_0", ylabel="X_1", title="unsafe: Y_1 - Y_0 >= -0.4 (right of the white line)")
fig.tight_layout()
fig.savefig("06_counterexample.png", dpi=120)
# --8<-- [end:plot]
