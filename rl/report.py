"""Tables, plots and report.md of `kbs experiment`, and the paper's measures of the adaptable interface.

Everything here reads what the runs wrote (metrics.jsonl, episodes.jsonl, guidance.jsonl, the
recording journal) or what `rl.experiment` aggregated from it; nothing trains.

The measures of the adaptable interface (paper, IV.D and VI), per run, with a test-ASR threshold
(10% by default):

- **environment sample efficiency**: the training environment steps (``train_steps`` of
  metrics.jsonl, summed over epochs) until the end of the first epoch whose test ASR reaches the
  threshold. A run that never reaches it has none ("not reached"): tables say how many of the
  seeds reached it, and the mean is over those only.
- **human-augmented sample efficiency**: the same counted in guidance marks: the salient cells
  the guide gave (one mark = one cell at one step, from guidance.jsonl) in the training episodes
  up to that epoch; 0 for an unguided run. Beside it, the environment steps the guidance saved per
  mark: (baseline's mean env steps to the threshold - this method's) / this method's mean marks
  to the threshold, when both reached it.
- **agent observations of the prey**: the training steps in which some predator was within
  ``k`` of the action ontology's moves (``kbs.grid``; k = 1: on or beside a live prey) before the step, in total and up
  to the epoch that reached the threshold: the trainer counts them (``train_prey_near`` of
  metrics.jsonl, k = 1); for another k, or a run of an older kbs, they are counted from the run's
  recording journal (``journal/done/*.ep``), and a run recorded with ``record = false`` then has
  none ("not computable", None).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from kbs.grid import move_distances

THRESHOLD = 0.10  #: test ASR an epoch must reach for the sample-efficiency measures
NEAR = 1  #: "observes the prey": a predator within this many of the ontology's moves of a live prey


def read_rows(path: Path) -> list[dict]:
    """A run's JSONL rows (metrics.jsonl, episodes.jsonl); a null measure (the trainer's "nothing to
    measure", NaN in memory) reads as NaN again."""
    if not path.exists():
        return []
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [{k: float("nan") if v is None else v for k, v in r.items()} for r in rows]


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# ---------------------------------------------------------------------- interface measures
def run_measures(d: Path, threshold: float = THRESHOLD, near: int = NEAR) -> dict:
    """The three measures of one run directory (see the module docstring)."""
    epochs = read_rows(d / "metrics.jsonl")
    episodes = read_rows(d / "episodes.jsonl")
    reached = next((i for i, r in enumerate(epochs) if r["ASR"] >= threshold), None)
    steps = np.cumsum([r["train_steps"] for r in epochs]).tolist() if epochs else []
    out: dict = {
        "threshold": threshold,
        "epoch_reached": None if reached is None else reached + 1,
        "env_steps_to_threshold": None if reached is None else int(steps[reached]),
        "env_steps_total": int(steps[-1]) if steps else 0,
    }
    # episode n is row n-1 of episodes.jsonl (both number the episodes of the run in the order played)
    epoch_of = {i + 1: r["epoch"] for i, r in enumerate(episodes)}
    last = out["epoch_reached"]
    g = d / "guidance.jsonl"
    marks = [(epoch_of.get(r["episode"]), len(r.get("cells", []))) for r in read_rows(g)]
    out["marks_total"] = sum(n for _, n in marks)
    out["marks_to_threshold"] = None if last is None else sum(n for e, n in marks if e is not None and e <= last)
    train = {i + 1 for i, r in enumerate(episodes) if r.get("kind") == "train"}
    if near == NEAR and epochs and all("train_prey_near" in r for r in epochs):  # counted by the trainer
        per = [int(r["train_prey_near"]) for r in epochs]
        out.update(
            prey_observations=sum(per),
            prey_observations_to_threshold=None if last is None else sum(per[:last]),
            near=near,
        )
    else:  # runs of an older kbs: from the recording journal
        out.update(_prey_observations(d, near, last, train))
    return out


def _run_rules(d: Path):
    """(rules, grid shape) of a run from its own copy of the ontologies and its config; (None, None), and so
    the Manhattan distance, when they cannot be read."""
    try:
        import kbs

        from .config import load_toml

        return kbs.load(d / "ontologies").rules, load_toml(d / "config.toml").shape
    except Exception:  # noqa: BLE001 - an old or damaged run: count in the paper's four moves
        return None, None


def _prey_observations(d: Path, near: int, last_epoch: int | None, train: set[int]) -> dict:
    from kbs.records import journal

    files = [f for f in journal.committed(d) + journal.pending(d) if journal.episode_of(f) in train]
    out = {"prey_observations": None, "prey_observations_to_threshold": None, "near": near}
    if not files:
        return out  # not recorded: the positions are not kept
    rules, shape = _run_rules(d)
    total = upto = 0
    for f in files:
        try:
            ep = journal.read(f)
        except ValueError:
            continue
        if ep.get("kind") != "train":
            continue
        st = ep["steps"]
        pred, prey, alive = st["predators"], st["prey"], st["prey_alive"]  # (T,P,2) (T,Q,2) (T,Q)
        if not len(pred):
            continue
        dist = move_distances(
            rules, shape, prey[:, None, :, :] - pred[:, :, None, :]
        )  # (T, P, Q): the predators' moves to the prey
        dist = np.where(alive[:, None, :], dist, 1 << 30)
        n = int((dist.min(axis=(1, 2)) <= near).sum())
        total += n
        if last_epoch is not None and ep.get("epoch", 0) <= last_epoch:
            upto += n
    out["prey_observations"] = total
    out["prey_observations_to_threshold"] = upto if last_epoch is not None else None
    return out


def interface_rows(per_run: dict[str, dict], methods, modes) -> list[dict]:
    """Per (method, mode): the measures over seeds (reached k of n; mean and 95% CI over the seeds that reached)."""
    from .stats import mean_ci

    rows = []
    for mode in modes:
        base_steps = None
        for method in methods:
            mine = {k: v for k, v in per_run.items() if k.startswith(f"{method}-{mode}-")}
            vals = list(mine.values())
            row = {
                "method": method,
                "mode": mode,
                "seeds": len(vals),
                "reached": sum(v["env_steps_to_threshold"] is not None for v in vals),
                "env_steps": mean_ci(v["env_steps_to_threshold"] for v in vals),
                "marks": mean_ci(v["marks_to_threshold"] for v in vals),
                "marks_total": mean_ci(v["marks_total"] for v in vals),
                "prey_observations": mean_ci(v["prey_observations"] for v in vals),
                "prey_observations_to_threshold": mean_ci(v["prey_observations_to_threshold"] for v in vals),
                "per_seed": mine,
            }
            if method == "baseline":
                base_steps = row["env_steps"]["mean"]
            rows.append(row)
        for row in rows:
            if row["mode"] != mode:
                continue
            m, marks = row["env_steps"]["mean"], row["marks"]["mean"]
            row["steps_saved_per_mark"] = (
                (base_steps - m) / marks if base_steps is not None and m is not None and marks else None
            )
    return rows


# ---------------------------------------------------------------------- formatting
def fmt_ci(ci: dict, pct: bool = False, digits: int = 1) -> str:
    """'12.3% ± 4.5' (mean ± the 95% interval's half-width), 'x (n=1)', or '-'."""
    m = ci.get("mean")
    if m is None:
        return "-"
    if pct:
        s = f"{100 * m:.{digits}f}%"
        return s + (f" ± {100 * ci['half']:.{digits}f}" if ci.get("half") is not None else " (n=1)")
    s = f"{m:,.{digits}f}"
    return s + (f" ± {ci['half']:,.{digits}f}" if ci.get("half") is not None else " (n=1)")


def fmt_p(p) -> str:
    if p is None:
        return "-"
    return f"{p:.3g}" if p >= 1e-3 else f"{p:.1e}"


def format_interface(rows: list[dict], thr: float = THRESHOLD) -> str:
    if not rows:
        return ""
    out = [
        f"## The adaptable interface's measures (test ASR threshold {thr:.0%})",
        "",
        "| method | mode | reached | env steps to threshold | guidance marks to threshold | env steps saved per mark "
        "| prey observations (training steps, predator within 1 move) | to threshold |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        saved = r.get("steps_saved_per_mark")
        out.append(
            f"| {r['method']} | {r['mode']} | {r['reached']}/{r['seeds']} | {fmt_ci(r['env_steps'], digits=0)} | "
            f"{fmt_ci(r['marks'], digits=0)} | {'-' if saved is None else f'{saved:.2f}'} | "
            f"{fmt_ci(r['prey_observations'], digits=0)} | {fmt_ci(r['prey_observations_to_threshold'], digits=0)} |"
        )
    out += [
        "",
        "Environment sample efficiency: training environment steps until the end of the first epoch whose test ASR "
        "reaches the threshold; human-augmented: the guidance marks (salient cells given, one per cell and step) "
        "until then; env steps saved per mark: (baseline's mean - this method's) / this method's mean marks. "
        "Means ± 95% t interval over the seeds that reached the threshold ('reached'); a seed that never did is "
        "not in the mean. Prey observations: training steps with some predator on or beside a live prey "
        "(counted by the trainer, train_prey_near of metrics.jsonl).",
        "",
    ]
    return "\n".join(out)


# ---------------------------------------------------------------------- plots
def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _band(ax, curves: np.ndarray, label: str, scale: float = 1.0, limits=(None, None)) -> bool:
    """Mean over seeds (rows) with a 95% t band; NaN entries (no value that epoch) left out per epoch.

    The band is clipped to `limits` (lowest, highest possible value, before `scale`): a t interval over
    few seeds reaches far past them (two seeds' ASR of 0 and 25% give 12.5% +- 159%), and a test ASR above
    100% is no value the run could have had. Returns whether any epoch had a mean to draw."""
    from .stats import mean_ci

    x = np.arange(1, curves.shape[1] + 1)
    cis = [mean_ci(curves[:, j]) for j in range(curves.shape[1])]
    m = np.array([np.nan if c["mean"] is None else c["mean"] for c in cis])
    lo = np.array([np.nan if c["lo"] is None else c["lo"] for c in cis])
    hi = np.array([np.nan if c["hi"] is None else c["hi"] for c in cis])
    lo, hi = (np.clip(b, limits[0], limits[1]) if limits != (None, None) else b for b in (lo, hi))
    (line,) = ax.plot(x, m * scale, marker="o", ms=3, label=label)
    ax.fill_between(x, lo * scale, hi * scale, alpha=0.2, color=line.get_color())
    return bool(np.isfinite(m).any())


def _curves_panel(ax, rows: list[dict], key: str, mode: str, scale: float, bounds, limits) -> None:
    """One mode's panel of `plot_curves`."""
    from matplotlib.ticker import MaxNLocator

    epochs, drawn = 0, False
    for r in rows:
        curves = np.array(r[key], dtype=float)
        if r["mode"] == mode and curves.size:
            drawn |= _band(ax, curves, f"{r['method']} ({r['seeds']} seeds)", scale, limits)
            epochs = max(epochs, curves.shape[1])
    if bounds and bounds.get(mode) is not None:
        ax.axhline(bounds[mode] * scale, ls="--", color="grey", lw=1, label="capture upper bound")
    if epochs:
        # every epoch trained, in every panel alike, even where none has a value (no successful test
        # episode: without data matplotlib's x axis is -0.05..0.05, ticks labelled as fractions of an epoch)
        ax.set_xlim(0.5, epochs + 0.5)
    if not drawn:
        ax.text(0.5, 0.5, "no epoch has a value", transform=ax.transAxes, ha="center", color="grey")
    ax.set_title(f"prey mode {mode}")
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=7)


def plot_curves(
    rows: list[dict], key: str, path: Path, ylabel: str, scale: float = 1.0, bounds=None, limits=(0.0, None)
) -> Path | None:
    """One panel per mode: `key` (a (seeds, epochs) array in each row) per method, mean with a 95% band over seeds,
    clipped to `limits` (the values possible, before `scale`; default: not below 0); `bounds` {mode: y} draws a
    dashed line (the capture upper bound)."""
    plt = _plt()
    if plt is None:
        return None
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    fig, axes = plt.subplots(1, len(modes), figsize=(4.4 * len(modes), 3.5), dpi=120, squeeze=False, sharey=True)
    for ax, mode in zip(axes[0], modes):
        _curves_panel(ax, rows, key, mode, scale, bounds, limits)
    # once every panel holds its data: the shared top then fits the highest band of any panel
    axes[0][0].set_ylim(bottom=0)
    axes[0][0].set_ylabel(ylabel)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_convergence(summary: dict, path: Path, cap: int) -> Path | None:
    """Fig 6: steps to capture per method, fixed and random start, mean over seeds with the 95% t interval;
    the paper's bars hatched beside."""
    plt = _plt()
    if plt is None:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.6), dpi=120)
    colors = {"baseline": "tab:red", "adaptable": "tab:green"}
    for ax, place in zip(axes, ("fixed", "random")):
        row = summary[place]
        methods = [m for m in ("baseline", "adaptable") if m in row]
        for i, m in enumerate(methods):
            ci = row[m]["steps"]
            if ci["mean"] is not None:
                err = None if ci["half"] is None else [[ci["half"]], [ci["half"]]]
                ax.bar(i - 0.2, ci["mean"], 0.4, yerr=err, capsize=4, color=colors[m], label=f"{m} (ours)")
            ax.bar(i + 0.2, row["paper"][m], 0.4, color=colors[m], alpha=0.35, hatch="//", label=f"{m} (paper)")
        ax.set_xticks(range(len(methods)), methods)
        r = row.get("ratio") or {}
        ratio = "-" if r.get("ratio") is None else f"{r['ratio']:.2f}x"
        ax.set_title(f"{place} start: ratio {ratio} (paper {row['paper']['ratio']}x)", fontsize=9)
        ax.set_ylabel(f"steps to capture (cap {cap:,})")
        top = max([row["paper"][m] for m in methods] + [row[m]["steps"]["mean"] or 0 for m in methods])
        ax.set_ylim(0, min(cap, top) * 1.15)  # an interval over few seeds may reach below 0 or past the cap
        ax.grid(alpha=0.3, axis="y")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _yerr(ci: dict, lowest: float, highest: float, scale: float = 1.0):
    """An error bar's [[below], [above]] the mean: `ci`'s t interval clipped to the values possible (an ASR
    in 0..1: over two seeds the interval of 0 and 25% is -146% .. 171%); None without an interval."""
    if ci["half"] is None:
        return None
    m = ci["mean"]
    return [[scale * (m - max(ci["lo"], lowest))], [scale * (min(ci["hi"], highest) - m)]]


def plot_ablation(rows: list[dict], path: Path) -> Path | None:
    """ASR per variant (mean over seeds, 95% t interval), one group per mode."""
    plt = _plt()
    if plt is None:
        return None
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    fig, axes = plt.subplots(1, len(modes), figsize=(max(5, 0.7 * len(rows)) + 1, 3.8), dpi=120, squeeze=False)
    for ax, mode in zip(axes[0], modes):
        mine = [r for r in rows if r["mode"] == mode and r.get("ASR", {}).get("mean") is not None]
        for i, r in enumerate(mine):
            ci = r["ASR"]
            ax.bar(
                i,
                100 * ci["mean"],
                0.7,
                yerr=_yerr(ci, 0.0, 1.0, 100.0),
                capsize=3,
                color="tab:grey" if i == 0 else "tab:blue",
            )
        ax.set_xticks(range(len(mine)), [r["variant"] for r in mine], rotation=40, ha="right", fontsize=8)
        ax.set_title(f"ablation, prey mode {mode}")
        ax.set_ylabel("test ASR (%)")
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(root: Path, title: str, sections: list[str], images: list[tuple[str, Path | None]]) -> Path:
    """root/report.md: the title, the images (relative links), then the sections (markdown)."""
    out = [f"# {title}", ""]
    for caption, p in images:
        if p is not None and Path(p).exists():
            out += [f"![{caption}]({Path(p).name})", ""]
    for s in sections:
        if s:
            out += [s.strip(), ""]
    path = root / "report.md"
    path.write_text("\n".join(out))
    return path
