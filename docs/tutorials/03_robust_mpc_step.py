"""Tutorial 3: one robust MPC step via the relaxation (IPOPT), checked exactly (HiGHS).

Solves one step of the paper's robust tracking problem on the Pendulum NNDM near a
speed limit, with the paper's reach formulation and with the naive one; certifies each
answer with exact MILPs; and solves the nominal step to global optimality. Run it from
any directory; it writes ``03_step.png``.
"""

# --8<-- [start:problem]
import matplotlib.pyplot as plt
import numpy as np
import scipy.sparse as sp
from matplotlib.patches import Rectangle

import milpreach as mr
from milpreach import systems
from milpreach.solvers import solve_miqp

pend = systems.pendulum()
eps = 1.0  # the paper's largest perturbation: |w| <= 1 on a torque in [-10, 10]
X = mr.Box([-np.pi, -1.0], [np.pi, 1.0])  # a speed limit |theta_dot| <= 1
prob = mr.RobustTracking(
    pend.dyn, Q=pend.Q, R=pend.R, X=X, U=pend.U, eps=eps, horizon=1
)

x = np.array([0.3, 0.8])  # moving towards the speed limit
refs = np.array([[0.3, 0.8], [0.45, 1.5]])  # r_k, r_{k+1}: the reference asks for more
# --8<-- [end:problem]

# --8<-- [start:ipopt]
steps = {}
for formulation in ["reach", "naive"]:
    ctl = mr.MPC(prob, formulation=formulation, solver="ipopt")
    steps[formulation] = step = ctl.solve(x, refs)
    print(f"{formulation:>5}: u = {step.u[0]:.4f}, cost {step.cost:.4f}, {step.status}")
reach_box = steps["reach"].sets[0]  # R_1 at the solution, from the recursion
print("reach: R_1 =", reach_box, "inside X:", X.contains_box(reach_box, tol=1e-7))
# --8<-- [end:ipopt]

# --8<-- [start:certify]
# The exact reachable box of x_{k+1} under u + w, w in [-eps, eps], for each answer.
exact = {}
for formulation, step in steps.items():
    exact[formulation] = hull = mr.reach(
        pend.dyn, x, step.u_nominal, eps, method="exact"
    )
    box = hull.boxes[0]
    inside = X.contains_box(box, tol=1e-7)
    print(f"{formulation:>5}: exact R_1 = {box}, inside X: {inside}")

# The exact box lies inside the relaxed one the reach step was built on ...
print(
    "exact inside relaxed:", reach_box.contains_box(exact["reach"].boxes[0], tol=1e-7)
)

# ... and for the naive answer the MILP also returns the worst perturbation; simulating
# it with the network confirms the speed limit is broken.
x0_w, u_w = exact["naive"].info["witnesses"][(1, 1, "max")]
worst = pend.dyn.step(x0_w, u_w[0])
w_star = u_w[0] - steps["naive"].u
print(f"naive: with w = {w_star[0]:+.4f}, theta_dot_(k+1) = {worst[1]:.4f} > 1")
# --8<-- [end:certify]

# --8<-- [start:exact]
# The nominal step (the naive formulation) solved to global optimality by HiGHS: the
# NNDM step as a big-M MILP, the quadratic cost by outer approximation (an MIQP).
enc = mr.encode(pend.dyn, horizon=1, x0=x, controls=pend.U)
x1, u0 = enc.state_columns(1), enc.map.columns("u", 0)
n = enc.model.n_cols
P = sp.lil_array((n, n))
P[np.ix_(x1, x1)] = prob.Qf  # (x_1 - r_1)' Qf (x_1 - r_1) + u_0' R u_0 + constant
P[np.ix_(u0, u0)] = prob.R
c = np.zeros(n)
c[x1] = -2 * prob.Qf @ refs[1]
offset = refs[1] @ prob.Qf @ refs[1] + prob.stage_cost(x, np.zeros(1), refs[0])
lower, upper = enc.model.col_lower.copy(), enc.model.col_upper.copy()
lower[x1], upper[x1] = np.maximum(lower[x1], X.lower), np.minimum(upper[x1], X.upper)
model = enc.model.with_objective(c, P=sp.csr_array(P), offset=offset)
best = solve_miqp(model.with_col_bounds(lower, upper))
u_exact = enc.map.value(best.x, "u", 0)
print(f"HiGHS: u = {u_exact[0]:.4f}, cost {best.objective:.4f}, {best.status}")
print(f"  certified: the optimum lies in [{best.dual_bound:.6f}, {best.objective:.6f}]")
print("global optimum <= IPOPT's:", best.objective <= steps["naive"].cost + 1e-6)
# --8<-- [end:exact]

# --8<-- [start:plot]
fig, ax = plt.subplots(figsize=(6.5, 4.2))
ax.axhspan(1.0, 1.6, color="tab:red", alpha=0.1, label=r"outside $X$: $\dot\theta > 1$")
rng = np.random.default_rng(0)
ws = rng.uniform(-eps, eps, size=(400, 1))
colors = {"reach": "tab:blue", "naive": "tab:orange"}
for formulation, step in steps.items():
    color = colors[formulation]
    nxt = pend.dyn.step(np.tile(x, (400, 1)), step.u + ws)  # x_{k+1} under sampled w
    ax.scatter(*nxt.T, s=3, color=color, alpha=0.5)
    box = exact[formulation].boxes[0]
    label = f"{formulation}: exact $R_1$"
    ax.add_patch(
        Rectangle(box.lower, *box.widths, fill=False, color=color, lw=2, label=label)
    )
ax.add_patch(
    Rectangle(
        reach_box.lower,
        *reach_box.widths,
        fill=False,
        color="k",
        ls="--",
        lw=1,
        label=r"reach: relaxed $R_1$ (the constraint)",
    )
)
ax.plot(*x, "ks", label="$x_k$")
ax.plot(*worst, "r*", ms=12, label="naive: worst case (MILP)")
ax.set_xlabel(r"$\theta$")
ax.set_ylabel(r"$\dot\theta$")
ax.set_title(r"One step under $|w| \leq 1$: where $x_{k+1}$ can land")
ax.legend(fontsize=7, loc="lower left")
ax.autoscale_view()
fig.tight_layout()
fig.savefig("03_step.png", dpi=120)
# --8<-- [end:plot]
