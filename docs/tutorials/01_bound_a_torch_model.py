"""Tutorial 1: bound a torch ReLU model with IBP, CROWN and the exact MILP.

Fits a small torch network to a pendulum's dynamics, imports it, and bounds its outputs
over a box of inputs three ways. Run it from any directory; it writes
``01_bounds.png``.
"""

# --8<-- [start:model]
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.patches import Rectangle

import milpreach as mr
from milpreach import systems
from milpreach.encoders import encode

# A torch model of the pendulum's dynamics, f(theta, theta_dot, tau) approximating
# d/dt [theta, theta_dot], fitted to the true ODE on a box of states and torques.
torch.manual_seed(0)
torch.set_num_threads(1)  # a network this small trains fastest on one thread
model = torch.nn.Sequential(
    torch.nn.Linear(3, 16),
    torch.nn.ReLU(),
    torch.nn.Linear(16, 16),
    torch.nn.ReLU(),
    torch.nn.Linear(16, 2),
)
pend = systems.pendulum()
domain = mr.Box([-1.0, -2.0, -3.0], [1.0, 2.0, 3.0])
z = domain.sample(4000, rng=0)
target = pend.true_dynamics(z[:, :2], z[:, 2:])
Z, T = torch.from_numpy(z).float(), torch.from_numpy(target).float()
optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
for _ in range(500):
    optimizer.zero_grad()
    loss = torch.nn.functional.mse_loss(model(Z), T)
    loss.backward()
    optimizer.step()
print(f"training MSE {loss.item():.4f}")

net = mr.ReLUNetwork.from_torch(model)  # float64, read-only weights
print(net)
# --8<-- [end:model]

# --8<-- [start:relaxed]
# Inputs: theta in [0.2, 0.8], theta_dot in [-1, 1], tau in [-2, 2].
box = mr.Box([0.2, -1.0, -2.0], [0.8, 1.0, 2.0])

ibp_box = mr.ibp(net, box)  # interval arithmetic, layer by layer
lin = mr.crown(net, box)  # linear bounds A_lo z + b_lo <= f(z) <= A_up z + b_up
crown_box = lin.box()  # ... concretized over the box
print("IBP  ", ibp_box)
print("CROWN", crown_box)

# Both are sound: every sampled output lies inside.
samples = box.sample(20_000, rng=1)
outputs = net.forward(samples)
print(
    "inside IBP:",
    ibp_box.contains(outputs).all(),
    " inside CROWN:",
    crown_box.contains(outputs).all(),
)
# --8<-- [end:relaxed]

# --8<-- [start:exact]
# The exact range: the network as the dynamics of a one-step NNDM with dt = 1, so the
# state increment x_1 - x_0 is exactly f(x_0, u). Its big-M MILP encoding is built once
# and re-solved with the objective +-(x_1[j] - x_0[j]) for each output j.
dyn = mr.NNDM(net, state_dim=2, dt=1.0)
enc = encode(
    dyn, horizon=1, x0=box.coords(slice(0, 2)), controls=[box.coords(slice(2, 3))]
)
print(enc)  # columns, rows, binaries: one per neuron the CROWN bounds leave unstable
solver = enc.to_highs()
lower, upper = [], []
for j in range(net.n_out):
    c = enc.state_objective(1, j) - enc.state_objective(0, j)
    low = solver.solve(c, sense="min").require_optimal()
    high = solver.solve(c, sense="max").require_optimal()
    lower.append(low.objective)
    upper.append(high.objective)
    # Re-check the maximizer: its inputs, run through net.forward, give the same value.
    x0, us, _ = enc.inputs(high.x)
    value = net.forward(np.concatenate([x0, us[0]]))[j]
    print(f"f_{j}: max {high.objective:.6f}, net.forward at the maximizer {value:.6f}")
exact_box = mr.Box(lower, upper)
print("exact", exact_box)

print(
    "area: IBP",
    ibp_box.volume(),
    "CROWN",
    crown_box.volume(),
    "exact",
    exact_box.volume(),
)
print(
    "exact inside CROWN inside IBP:",
    crown_box.contains_box(exact_box, tol=1e-7),
    ibp_box.contains_box(crown_box),
)
# --8<-- [end:exact]

# --8<-- [start:plot]
fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))

# Left: the output plane, the sampled outputs and the three boxes.
left.scatter(outputs[:, 0], outputs[:, 1], s=1, color="0.6", label="sampled f(z)")
for b, name, color in [
    (ibp_box, "IBP", "tab:red"),
    (crown_box, "CROWN", "tab:blue"),
    (exact_box, "exact (MILP)", "k"),
]:
    w, h = b.widths
    left.add_patch(Rectangle(b.lower, w, h, fill=False, lw=2, color=color, label=name))
left.set_xlabel(r"$f_0 = \dot\theta$")
left.set_ylabel(r"$f_1 = \ddot\theta$")
left.set_title("Output bounds over the input box")
left.legend(loc="upper right", fontsize=8)
left.autoscale_view()

# Right: along a line through the box (tau varies, theta and theta_dot at their
# centers), f_1 lies between CROWN's two linear functions, which hold on the whole box.
t = np.linspace(box.lower[2], box.upper[2], 200)
line = np.tile(box.center, (t.size, 1))
line[:, 2] = t
lo_lin, hi_lin = lin.evaluate(line)
right.plot(t, net.forward(line)[:, 1], color="k", label=r"$f_1$ on the line")
right.plot(t, lo_lin[:, 1], "--", color="tab:blue", label="CROWN lower / upper line")
right.plot(t, hi_lin[:, 1], "--", color="tab:blue")
right.axhline(ibp_box.lower[1], color="tab:red", lw=1, label="IBP interval")
right.axhline(ibp_box.upper[1], color="tab:red", lw=1)
right.axhline(exact_box.lower[1], color="k", lw=1, ls=":", label="exact range")
right.axhline(exact_box.upper[1], color="k", lw=1, ls=":")
right.set_xlabel(r"$\tau$ (with $\theta = 0.5$, $\dot\theta = 0$)")
right.set_title("CROWN's linear bounds along a line")
right.legend(fontsize=8)
fig.tight_layout()
fig.savefig("01_bounds.png", dpi=120)
# --8<-- [end:plot]
