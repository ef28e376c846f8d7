"""Tutorial 3: one robust MPC step solved exactly (HiGHS) and through the relaxation (IPOPT).

Solves one step of the paper's robust tracking problem on the shipped Pendulum NNDM near
a speed limit, globally with the ``exact`` formulation and locally with the paper's
``reach`` formulation; compares their costs, controls and reachable boxes; runs
``cross_validate``; and repeats the comparison on the DubinsCar near the edge of its
arena. Run it from any directory; it writes ``03_step.png``.
"""

# --8<-- [start:problem]
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

import milpreach as mr
from milpreach import systems

pend = systems.pendulum()
eps = 1.0  # the paper's largest perturbation: |w| <= 1 on a torque in [-10, 10]
X = mr.Box([-np.pi, -1.0], [np.pi, 1.0])  # a speed limit |theta_dot| <= 1
prob = mr.RobustTracking(
    pend.dyn, Q=pend.Q, R=pend.R, X=X, U=pend.U, eps=eps, horizon=1
)

x = np.array([-0.5, 0.9])  # close to the limit, and gravity speeds it up
refs = np.array([[-0.5, 0.9], [-0.35, 1.6]])  # r_k, r_{k+1}: past the limit
# --8<-- [end:problem]

# --8<-- [start:exact]
exact = mr.MPC(prob, "exact", "highs").solve(x, refs)
print(exact)
print(f"  certified: the optimum lies in [{exact.lower_bound:.10f}, "
      f"{exact.upper_bound:.10f}]")
info = exact.info
print(f"  {info['nodes']} cells, {info['leaves']} leaves, {info['qps']} QPs; "
      f"{info['binaries']} unstable ReLUs; {info['scenarios']} scenario(s); "
      f"re-simulation error {info['state_error']:.1e}")
print(" ", info["adversary"])
assert exact.status == "optimal" and info["adversary"].certified
# --8<-- [end:exact]

# --8<-- [start:milp]
# An independent exact solver: one big-M MILP master on HiGHS (slower, same optimum).
master = mr.MPC(prob, "exact", "highs", method="milp").solve(x, refs)
print(master, f"gap {master.upper_bound - master.lower_bound:.1e}")
print("same optimum:", abs(master.cost - exact.cost) <= 1e-6 * (1 + exact.cost))

# A search stopped early is never reported optimal: it keeps both bounds.
stopped = mr.MPC(prob, "exact", "highs", node_limit=2).solve(x, refs)
print(stopped, stopped.info["message"])
print(f"  lower {stopped.lower_bound:.4f} <= optimum <= upper "
      f"{stopped.upper_bound:.4f}")
assert stopped.status == "feasible" and stopped.lower_bound <= exact.cost
# --8<-- [end:milp]

# --8<-- [start:reach]
relaxed = mr.MPC(prob, "reach", "ipopt").solve(x, refs)
print(relaxed)
print(f"  IPOPT: {relaxed.info['return_status']} in "
      f"{relaxed.info['iterations']} iterations; CasADi boxes = numpy boxes: "
      f"{relaxed.info['casadi_matches_numpy']}")
print("  R_1 =", relaxed.sets[0])
# --8<-- [end:reach]

# --8<-- [start:compare]
print(f"cost: exact {exact.cost:.5f} <= reach {relaxed.cost:.5f} "
      f"(+{100 * (relaxed.cost / exact.cost - 1):.1f}% for the relaxation)")
print(f"torque: exact {exact.u[0]:+.4f}, reach {relaxed.u[0]:+.4f}")

# The exact reachable box of x_{k+1} under u + w, |w| <= eps, for each answer.
hulls = {
    name: mr.reach(pend.dyn, x, step.u_nominal, eps, method="exact").boxes[0]
    for name, step in [("exact", exact), ("reach", relaxed)]
}
for name, box in hulls.items():
    print(f"{name:>5}: exact R_1 = {box}, "
          f"top speed {box.upper[1]:.4f}")
print("exact hull inside the relaxed box:",
      relaxed.sets[0].contains_box(hulls["reach"], tol=1e-7))
# What the page says of these numbers, checked whenever the tests run the script:
assert exact.cost < relaxed.cost and hulls["exact"].upper[1] <= 1.0 + 1e-7
# --8<-- [end:compare]

# --8<-- [start:crossval]
cv = mr.cross_validate(prob, x, refs)
print(cv.table())
assert cv.ok, cv.failures
# --8<-- [end:crossval]

# --8<-- [start:car]
car = systems.dubins_car()
car_prob = mr.RobustTracking(
    car.dyn, Q=car.Q, R=car.R, X=car.X, U=car.U, eps=1.0, horizon=1
)
car_x = np.array([-0.65, 0.98, 0.3])  # 2 cm below the edge p_y = 1, heading up
car_refs = car.planner(target=[0.7, 0.9], horizon=1)(0, car_x)
car_steps = {
    name: mr.MPC(car_prob, name, solver).solve(car_x, car_refs)
    for name, solver in [("exact", "highs"), ("reach", "ipopt")]
}
for name, step in car_steps.items():
    print(f"{name:>5}: {step}")
car_hulls = {
    name: mr.reach(car.dyn, car_x, step.u_nominal, 1.0, method="exact").boxes[0]
    for name, step in car_steps.items()
}
car_cv = mr.cross_validate(car_prob, car_x, car_refs)
print("car:", car_cv)
assert car_cv.ok and car_steps["exact"].cost < car_steps["reach"].cost
# --8<-- [end:car]

# --8<-- [start:plot]
fig, axes = plt.subplots(1, 2, figsize=(10, 4.4))
rng = np.random.default_rng(0)
colors = {"exact": "tab:green", "reach": "tab:blue"}
panels = [
    ("Pendulum", prob, x, {"exact": exact, "reach": relaxed}, hulls, "theta"),
    ("DubinsCar", car_prob, car_x, car_steps, car_hulls, "p"),
]
for ax, (title, p, x0, steps, boxes, names) in zip(axes, panels):
    ws = rng.uniform(-p.eps, p.eps, size=(500, p.control_dim))  # sampled w
    for name, step in steps.items():
        nxt = p.dyn.step(np.tile(x0, (500, 1)), step.u + ws)  # where x_{k+1} lands
        ax.scatter(nxt[:, 0], nxt[:, 1], s=2, color=colors[name], alpha=0.4)
        box = boxes[name]
        ax.add_patch(Rectangle(box.lower[:2], *box.widths[:2], fill=False,
                               color=colors[name], lw=2,
                               label=f"{name} answer: exact $R_1$ (MILP)"))
    R1 = steps["reach"].sets[0]
    ax.add_patch(Rectangle(R1.lower[:2], *R1.widths[:2], fill=False, color="k",
                           ls="--", lw=1,
                           label="reach answer: relaxed $R_1$ (its constraint)"))
    ax.axhline(1.0, color="tab:red", lw=1.5, label="the state limit")
    ax.autoscale_view()
    if names == "theta":
        ax.set_xlabel(r"$\theta$")
        ax.set_ylabel(r"$\dot\theta$")
    else:
        ax.set_xlabel(r"$p_x$")
        ax.set_ylabel(r"$p_y$")
    ax.set_title(title)
fig.suptitle(r"Where $x_{k+1}$ can land under $u + w$, $|w| \leq 1$ (dots: samples)")
handles, labels = axes[0].get_legend_handles_labels()
fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
fig.tight_layout(rect=(0, 0.07, 1, 1))
fig.savefig("03_step.png", dpi=120)
# --8<-- [end:plot]
