"""Tutorial 5: reproduce the paper's tables on a tiny configuration, read the outputs.

The real run is one command, ``milpreach reproduce`` (``--quick`` for a short
version); this script runs the same code path through the Python API on a configuration
small enough to finish in seconds, then reads what it wrote. Run it from any directory:
it writes ``reproduce-tiny/`` (the reproduction's outputs) and ``05_episode.png``.
"""

# --8<-- [start:config]
import csv
import json
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from milpreach import experiments as ex

paper = ex.full_config()  # the paper's protocol: every sweep, every eps, 50/20 episodes
print([sweep.name for sweep in paper.sweeps])

# Table 1's Pendulum sweep, cut down: 2 episodes of 15 steps, one eps, tube vs reach.
table1 = paper.sweep("table1-pendulum")
print(table1.episodes, table1.steps, table1.eps, [m.label for m in table1.methods])
tiny_sweep = replace(
    table1,
    episodes=2,
    steps=15,
    eps=(0.1,),
    methods=(ex.TUBE, ex.REACH),
    method_episodes=(),
)
tiny = ex.ReproductionConfig(
    name="tiny",
    sweeps=(tiny_sweep,),
    # the feedback-gain study too, on a short horizon
    feedback=ex.FeedbackConfig(steps=10),
)
# --8<-- [end:config]

# --8<-- [start:run]
out = Path("reproduce-tiny")
result = ex.run_all(out, config=tiny, workers=1, progress=False)
print(result.summary())
# --8<-- [end:run]

# --8<-- [start:outputs]
print(sorted(p.name for p in out.iterdir()))

# The tables: Markdown for reading, CSV for analysis; the paper's numbers beside ours.
print((out / "table1.md").read_text())
with open(out / "table1.csv", newline="") as f:
    for row in csv.DictReader(f):
        print(
            row["method"],
            row["eps"],
            "cost",
            row["cost"],
            "paper cost",
            row["paper_cost"],
        )

# The same rows as values, without going through files.
for row in result.rows:
    print(
        f"{row.method:>6}: cost {row.cost:.4f}, error {row.error:.4f}, "
        f"mean set area {row.set_area:.2e}"
    )

# The paper's qualitative claims, checked on these numbers.
for check in result.checks:
    print("pass" if check.passed else "FAIL", check.name)
# --8<-- [end:outputs]

# --8<-- [start:runs]
runs = json.loads((out / "runs.json").read_text())
print(list(runs))  # config, machine, rows, checks, feedback, episodes, ...
episode = runs["episodes"][0]
print(episode["job"])
print(list(episode["per_step"]))

# The first episode of each method: the angle, its reference, and the interval hull of
# the set each controller bounded the next state with (reach box R_1, tube set Z_k).
fig, ax = plt.subplots(figsize=(6.5, 3.8))
colors = {"tube": "tab:orange", "reach": "tab:blue"}
for ep in result.episodes:
    if ep.job.episode != 0:
        continue
    method = ep.job.method.formulation
    k = np.arange(1, len(ep.stage_error) + 1)
    ax.fill_between(
        k,
        ep.set_lower[:, 0],
        ep.set_upper[:, 0],
        color=colors[method],
        alpha=0.25,
        label=f"{method}: set around the next state",
    )
    ax.plot(
        np.arange(len(ep.states)),
        ep.states[:, 0],
        color=colors[method],
        lw=1.5,
        label=f"{method}: theta",
    )
    reference = ep.references[:, 0]
ax.plot(k, reference, "k--", lw=1, label="reference")
ax.set_xlabel("step k")
ax.set_ylabel("theta [rad]")
ax.set_title(r"Pendulum, $\varepsilon = 0.1$, episode 0")
ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig("05_episode.png", dpi=120)
# --8<-- [end:runs]
