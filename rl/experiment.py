"""`kbs experiment`: the paper's protocol with both methods side by side, over seeds and prey modes.

    kbs experiment                                   # paper preset (examples/paper.toml); both methods; mode R; seed 0
    kbs experiment --name exp1 --seeds 0 1 2 --modes F R --workers 2
    kbs experiment --config examples/strong.toml --guidance-rate 0.5   # any TrainConfig key applies to every run

The methods (paper, Table III)::

    method      paper's name       replay   guidance (training episodes only)
    baseline    MADRL              per      none
    adaptable   Adaptable MADRL    aper     the configured source (default: the scripted oracle)

Every (method, mode, seed) is one `kbs train` run under ``RUNS_DIR/NAME/`` — itself a runs
directory, so ``kbs query --runs-dir runs/NAME`` and ``kbs explain --runs-dir runs/NAME --run
adaptable-R-s0 --episode 12`` see every run of the experiment, each recorded as it goes.
Re-running the same command continues: finished runs are kept, a killed run resumes from its
last checkpoint. The results go to ``RUNS_DIR/NAME/results.md`` (mean ± sd over seeds, the
paper's figures beside), ``results.json`` and ``asr.png`` (test ASR per epoch, mean over seeds).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from kbs.paths import child_dir

from .config import ConfigError, TrainConfig
from .train import PAPER_TABLE_III

METHODS = {
    "baseline": {"paper": "MADRL (baseline)", "label": "MADRL", "replay": "per", "guided": False},
    "adaptable": {"paper": "Adaptable MADRL", "label": "Adaptable MADRL", "replay": "aper", "guided": True},
}


def run_configs(
    base: TrainConfig, name: str, seeds: Sequence[int], modes: Sequence[str], methods: Sequence[str]
) -> list[TrainConfig]:
    """One TrainConfig per (method, mode, seed), under runs_dir/name/."""
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"unknown method {m!r}: {', '.join(METHODS)}")
    if not seeds or not modes or not methods:
        raise ConfigError("an experiment needs at least one seed, one mode and one method")
    root = child_dir(base.runs_dir, name, "experiment name")
    guidance = base.guidance if base.guidance != "none" else "oracle"
    out = []
    for method in methods:
        spec = METHODS[method]
        for mode in modes:
            for seed in seeds:
                cfg = dataclasses.replace(
                    base,
                    runs_dir=str(root),
                    seed=int(seed),
                    prey_mode=mode,
                    replay=spec["replay"],
                    guidance=guidance if spec["guided"] else "none",
                    name=f"{method}-{mode}-s{seed}",
                )
                out.append(cfg.validate())
    return out


def _run_one(cfg: TrainConfig) -> dict:
    """Train (or resume, or just read) one run; returns its summary and per-epoch ASR."""
    os.environ.setdefault("OMP_NUM_THREADS", str(cfg.threads))  # before torch is imported in a worker
    from .train import run_dir, set_threads, train

    set_threads(cfg.threads)  # before any work (train() sets it again)

    d = run_dir(cfg)
    summary = d / "summary.json"
    _same_config(cfg, d)
    if not summary.exists():
        resume = (d / "checkpoint.pt").exists() or (d / "config.toml").exists()
        train(cfg, resume=resume, log=lambda *a: None)
    rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
    return {"run": cfg.name, "summary": json.loads(summary.read_text()), "asr": [r["ASR"] for r in rows]}


def _same_config(cfg: TrainConfig, d: Path) -> None:
    """A run of this name already there must have been started with this configuration."""
    from .config import load_toml

    if not (d / "config.toml").exists():
        return
    mine, theirs = dataclasses.asdict(cfg), dataclasses.asdict(load_toml(d / "config.toml"))
    # runs_dir says where, not what: the same experiment may be reached by another path
    diff = sorted(k for k in mine if k not in ("progress", "tensorboard", "runs_dir") and mine[k] != theirs.get(k))
    if diff:
        what = ", ".join(f"{k}: {theirs.get(k)!r} there, {mine[k]!r} now" for k in diff[:4])
        raise ConfigError(f"{d} was started with another configuration ({what}); give the experiment another --name")


def _mean_sd(xs) -> tuple[float | None, float | None]:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not xs:
        return None, None
    return float(np.mean(xs)), float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0


def aggregate(results: list[dict], methods, modes) -> list[dict]:
    rows = []
    for method in methods:
        for mode in modes:
            mine = [r for r in results if r["run"].startswith(f"{method}-{mode}-")]
            row = {"method": method, "paper_name": METHODS[method]["paper"], "mode": mode, "seeds": len(mine)}
            for key in ("ASR", "ASST", "ASE", "steps_to_capture"):
                row[key] = _mean_sd([r["summary"].get(key) for r in mine])
            asr = np.array([r["asr"] for r in mine], dtype=float) if mine else np.zeros((0, 0))
            row["asr_per_epoch"] = asr.mean(0).tolist() if asr.size else []
            rows.append(row)
    return rows


def format_results(rows: list[dict], title: str) -> str:
    def f(ms, pct=False):
        m, s = ms
        if m is None:
            return "-"
        return f"{m:.1%} ± {s:.1%}" if pct else f"{m:.1f} ± {s:.1f}"

    out = [
        f"# {title}",
        "",
        "| method | mode | seeds | ASR | ASST | ASE | steps to capture | paper: ASR / ASST / ASE |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        p = PAPER_TABLE_III[r["paper_name"]]
        out.append(
            f"| {r['method']} ({METHODS[r['method']]['label']}) | {r['mode']} | {r['seeds']} | {f(r['ASR'], True)} | "
            f"{f(r['ASST'])} | {f(r['ASE'])} | {f(r['steps_to_capture'])} | "
            f"{p['ASR']:.1%} / {p['ASST']} / {p['ASE']} |"
        )
    out += [
        "",
        "Mean ± standard deviation over seeds; ASR over all test episodes of a run. The paper's figures "
        "are on its own reward scale (Table III).",
    ]
    return "\n".join(out) + "\n"


def plot(rows: list[dict], path: Path) -> Path | None:
    """Test ASR per epoch, one line per method and mode (mean over seeds); None without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    from matplotlib.ticker import MaxNLocator

    modes = list(dict.fromkeys(r["mode"] for r in rows))
    fig, axes = plt.subplots(1, len(modes), figsize=(4.2 * len(modes), 3.4), dpi=120, squeeze=False, sharey=True)
    top = max([5.0] + [100 * x for r in rows for x in r["asr_per_epoch"]])
    for ax, mode in zip(axes[0], modes):
        for r in rows:
            if r["mode"] == mode and r["asr_per_epoch"]:
                ax.plot(
                    range(1, len(r["asr_per_epoch"]) + 1),
                    [100 * x for x in r["asr_per_epoch"]],
                    marker="o",
                    label=f"{r['method']} ({METHODS[r['method']]['label']})",
                )
        ax.set_title(f"prey mode {mode}")
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylim(0, top * 1.05)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("test ASR (%), mean over seeds")
    axes[0][-1].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def run_experiment(base: TrainConfig, name: str, seeds, modes, methods, workers: int = 1, log=print) -> dict:
    from .train import preflight, run_dir

    cfgs = run_configs(base, name, seeds, modes, methods)
    root = child_dir(base.runs_dir, name, "experiment name")
    kb = None
    for c in cfgs:  # refuse a bad or changed configuration before any run starts or any directory is made
        kb = preflight(c, kb)
        _same_config(c, run_dir(c))
    root.mkdir(parents=True, exist_ok=True)
    if base.guidance == "web":  # one page for the whole experiment, naming the run being trained
        from .guidance import shared_page

        if workers > 1:
            log("guidance web: the runs train one after another (one person, one page)")
            workers = 1
        log(f"guidance page: {shared_page(base.shape, base.n_predators, base.guide_host, base.guide_port).url}")
    for c in cfgs:
        c.progress = c.progress and workers == 1
    log(
        f"experiment {name}: {len(cfgs)} runs ({', '.join(methods)} x modes {' '.join(modes)} x seeds "
        f"{' '.join(map(str, seeds))}) in {root}/"
    )
    results = []
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for r in ex.map(_run_one, cfgs):
                log(f"  {r['run']}: ASR {r['summary']['ASR']:.1%}")
                results.append(r)
    else:
        for c in cfgs:
            r = _run_one(c)
            log(f"  {r['run']}: ASR {r['summary']['ASR']:.1%}")
            results.append(r)
    rows = aggregate(results, methods, modes)
    title = f"kbs experiment {name}: preset {base.preset}, {base.epochs} epochs x {base.episodes_per_epoch} episodes"
    text = format_results(rows, title)
    (root / "results.md").write_text(text)
    (root / "results.json").write_text(json.dumps({"runs": results, "table": rows}, indent=1))
    png = plot(rows, root / "asr.png")
    return {"table": rows, "text": text, "plot": png, "dir": root}
