"""Held-out success (20 seeds from 200000, every 5,000 steps) against training wall-clock
time for this folder's runs and 0.18.0's `sac-reach-net-command`.

    python benchmarks/results/agents_0.19/plot_success_vs_time.py   # writes success_vs_time.png beside it
"""
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
RUNS = {
    "sac-reach-net-command (0.18.0): no precision term": HERE.parent / "agents_0.18" / "sac_reach_net_command_eval.csv",
    "precision weight 1, scale 2 mm": HERE / "sac_prec2_eval.csv",
    "precision weight 1, scale 1 mm": HERE / "sac_prec1_eval.csv",
    "precision weight 1, scale 2 mm, gamma 0.95": HERE / "sac_prec2g95_eval.csv",
    "sac-reach-precision: weight 2, scale 2 mm": HERE / "sac_reach_precision_eval.csv",
}
fig, ax = plt.subplots(figsize=(7, 4.2))
for label, path in RUNS.items():
    rows = list(csv.DictReader(path.open()))
    ax.plot([float(r["wall_s"]) / 60 for r in rows], [100 * float(r["success_rate"]) for r in rows], marker="o", label=label)
ax.set_xlabel("training wall-clock time (min, evaluations excluded), two runs side by side on 2 cores")
ax.set_ylabel("held-out Reach success (%), 20 seeds")
ax.set_ylim(0, 105)
ax.grid(alpha=0.3)
ax.legend(fontsize=7, loc="lower right")
fig.tight_layout()
fig.savefig(HERE / "success_vs_time.png", dpi=120)
print(HERE / "success_vs_time.png")
