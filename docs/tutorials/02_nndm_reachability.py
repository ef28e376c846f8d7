"""Tutorial 2: multi-step reachability of an NNDM, and the wrapping effect.

Bounds where the shipped Pendulum NNDM can be after 1..6 steps under perturbed controls,
with interval arithmetic, per-step CROWN, the paper's recursion, unrolled CROWN and the
exact MILP. Run it from any directory; it writes ``02_reach.png``.
"""

# --8<-- [start:setup]
import time

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

import milpreach as mr
from milpreach import systems

pend = (
    systems.pendulum()
)  # the paper's Pendulum: a trained 3-32-32-2 ReLU NNDM, dt = 0.1
dyn = pend.dyn
x0 = mr.Box.linf([0.5, 0.0], 0.05)  # theta in [0.45, 0.55], theta_dot in [-0.05, 0.05]
us = np.full((6, 1), 1.0)  # nominal torque u_0..u_5
eps = 0.1  # each applied torque is u_i + w_i with |w_i| <= 0.1

# Simulated perturbed trajectories: x_0 uniform in its box, w_i uniform in [-eps, eps].
rng = np.random.default_rng(0)
starts = x0.sample(5000, rng=rng)
ws = rng.uniform(-eps, eps, size=(5000, len(us), 1))
trajectories = dyn.rollout(starts, us, ws)  # (5000, 7, 2): x_0..x_6
# --8<-- [end:setup]

# --8<-- [start:reach]
methods = ["ibp", "per-step", "recursion", "unrolled", "exact"]
results = {}
for method in methods:
    start = time.perf_counter()
    results[method] = mr.reach(dyn, x0, us, eps, method=method)
    seconds = time.perf_counter() - start
    areas = results[method].volumes()
    shown = np.array2string(areas, precision=4)
    print(f"{method:>9}: {seconds:6.3f} s, area of R_1..R_6 = {shown}")

exact = results["exact"]
print("every MILP closed:", exact.sound)
for k, hull in enumerate(exact.boxes, start=1):
    # The exact hull holds every simulated state, and sits inside every relaxed box.
    assert hull.contains(trajectories[:, k], tol=1e-6).all()
    for method in methods[:-1]:
        assert results[method].boxes[k - 1].contains_box(hull, tol=1e-6), (method, k)
print("exact hull inside every relaxed box; every sample inside the exact hull")
# --8<-- [end:reach]

# --8<-- [start:recursion]
# The recursion keeps x_k as linear functions of (x_0, u_0, ..., u_{k-1}) and
# concretizes only at the end (Corollary 1); per-step concretizes at every step.
last = results["recursion"].bounds[-1]
print("x_6 bounded by linear functions of", last.n_in, "inputs:", last.lower_A.shape)
print("R_6 from the recursion:", last.box())
ratio = results["per-step"].volumes() / results["recursion"].volumes()
print("per-step / recursion area:", np.array2string(ratio, precision=2))
# --8<-- [end:recursion]

# --8<-- [start:plot]
fig, (left, right) = plt.subplots(1, 2, figsize=(11.5, 4.6))
styles = {
    "per-step": ("tab:orange", "-"),
    "recursion": ("tab:blue", "-"),
    "unrolled": ("tab:green", "--"),
    "exact": ("k", "-"),
}
for k in range(1, len(us) + 1):
    left.scatter(*trajectories[:, k].T, s=0.5, color="0.65")
    for method, (color, ls) in styles.items():
        box = results[method].boxes[k - 1]
        label = method if k == 1 else None
        w, h = box.widths
        left.add_patch(
            Rectangle(
                box.lower, w, h, fill=False, color=color, ls=ls, lw=1.3, label=label
            )
        )
left.add_patch(
    Rectangle(x0.lower, *x0.widths, color="0.3", alpha=0.5, label="$x_0$ box")
)
left.set_xlabel(r"$\theta$ [rad]")
left.set_ylabel(r"$\dot\theta$ [rad/s]")
left.set_title(r"Reach boxes $R_1, \dots, R_6$ and sampled states")
left.legend(fontsize=8, loc="upper left")
left.autoscale_view()

steps = np.arange(1, len(us) + 1)
for method in methods:
    color, ls = styles.get(method, ("tab:red", ":"))
    right.semilogy(
        steps, results[method].volumes(), ls, color=color, marker="o", label=method
    )
right.set_xlabel("step k")
right.set_ylabel(r"area of $R_k$")
right.set_title("The wrapping effect")
right.legend(fontsize=8)
fig.tight_layout()
fig.savefig("02_reach.png", dpi=120)
# --8<-- [end:plot]
