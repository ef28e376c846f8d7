"""Tutorial 4: bring your own model: ONNX import, its exact encoding in a cvxpy problem.

Writes an ONNX file of a dynamics network, imports it, encodes the NNDM over three
steps as a big-M MILP and composes that encoding with a cvxpy problem of our own. Run
it from any directory; it writes ``pendulum.onnx`` and ``04_plan.png``.
"""

# --8<-- [start:onnx]
import warnings

import cvxpy as cp
import matplotlib.pyplot as plt
import numpy as np
import onnxruntime
import torch

import milpreach as mr
from milpreach import systems

# Stand-in for a model trained elsewhere: the shipped Pendulum network, as a torch
# module, exported to ONNX. (torch's default exporter needs the onnxscript package; the
# TorchScript exporter does not, and warns that it is deprecated.)
module = systems.pendulum().dyn.net.to_torch()
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    torch.onnx.export(
        module,
        (torch.zeros(1, 3, dtype=torch.float64),),
        "pendulum.onnx",
        input_names=["z"],
        output_names=["f"],
        dynamic_axes={"z": {0: "batch"}, "f": {0: "batch"}},
        dynamo=False,
    )

net = mr.ReLUNetwork.from_onnx("pendulum.onnx")  # Gemm/MatMul+Add/Relu graphs
print(net)

# The imported network computes what onnxruntime computes from the same file.
session = onnxruntime.InferenceSession(
    "pendulum.onnx", providers=["CPUExecutionProvider"]
)
z = np.random.default_rng(0).uniform(-1, 1, size=(100, 3))
reference = session.run(None, {"z": z})[0]
print("max |difference| vs onnxruntime:", np.abs(net.forward(z) - reference).max())

dyn = mr.NNDM(net, state_dim=2, dt=0.1)  # inputs [theta, theta_dot; tau]
# --8<-- [end:onnx]

# --8<-- [start:encode]
# The NNDM unrolled over 3 steps from a known state, torque in [-3, 3], as a big-M MILP.
x0 = np.array([0.5, 0.0])
horizon = 3
enc = mr.encode(dyn, horizon=horizon, x0=x0, controls=mr.Box([-3.0], [3.0]))
print(enc)
stats = enc.stats
print(
    f"{stats.n_relu} ReLUs: {stats.n_active} always active, {stats.n_inactive} never, "
    f"{stats.n_unstable} with a binary"
)
# --8<-- [end:encode]

# --8<-- [start:cvxpy]
# The encoding as cvxpy objects: expressions for every x_k and u_i, and the constraints
# that tie them together through the network. Add our own objective and constraints.
v, constraints = enc.to_cvxpy()
xs, us = v["x"], v["u"]  # x_0..x_3, each (2,); u_0..u_2, each (1,)
target = np.array([0.7, 0.0])
objective = cp.norm1(xs[horizon] - target) + 0.01 * sum(cp.abs(u[0]) for u in us)
speed_limit = [x[1] <= 0.3 for x in xs[1:]]  # theta_dot <= 0.3 along the way
problem = cp.Problem(cp.Minimize(objective), constraints + speed_limit)
problem.solve(solver="HIGHS")  # a MILP: the ReLUs' binaries are integer variables
print(problem.status, f"objective {problem.value:.4f}")

plan = np.array([u.value for u in us])  # (3, 1)
planned = np.array([x.value for x in xs])  # (4, 2): the states the MILP encodes
# The exact encoding: simulating the plan on the NNDM gives the same states.
simulated = dyn.rollout(x0, plan)
print("torque plan", plan.ravel())
print("max |encoded - simulated| state:", np.abs(planned - simulated).max())
# --8<-- [end:cvxpy]

# --8<-- [start:plot]
fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
k = np.arange(horizon + 1)
left.plot(k, simulated[:, 0], "o-", label=r"$\theta$ (simulated)")
left.plot(k, simulated[:, 1], "s-", label=r"$\dot\theta$ (simulated)")
left.plot(k, planned[:, 0], "k+", ms=12, label="encoded states (MILP)")
left.plot(k, planned[:, 1], "k+", ms=12)
left.axhline(target[0], color="tab:blue", ls=":", label=r"target $\theta$")
left.axhline(0.3, color="tab:red", ls="--", lw=1, label=r"$\dot\theta \leq 0.3$")
left.set_xlabel("step k")
left.set_title("The optimal plan through the encoded NNDM")
left.legend(fontsize=8)
right.bar(np.arange(horizon), plan[:, 0], width=0.5, color="tab:purple")
right.axhline(3.0, color="0.5", lw=1, ls="--")
right.axhline(-3.0, color="0.5", lw=1, ls="--")
right.set_ylim(-3.5, 3.5)
right.set_xticks(np.arange(horizon))
right.set_xlabel("step i")
right.set_ylabel(r"$\tau_i$")
right.set_title("Torque plan (bounds dashed)")
fig.tight_layout()
fig.savefig("04_plan.png", dpi=120)
# --8<-- [end:plot]
