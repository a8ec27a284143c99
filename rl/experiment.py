"""`kbs experiment`: the paper's protocol with both methods side by side, over seeds and prey modes.

    kbs experiment                                   # paper preset; both methods; modes F and R; seeds 0-9
    kbs experiment --name exp1 --seeds 0 1 2 --modes F R --workers 2
    kbs experiment --convergence                     # and Fig 6: the no-step-limit test of the mode-F runs
    kbs experiment --ablation                        # each part of the augmentation alone (seeds 0-4)
    kbs experiment --config examples/strong.toml --guidance-rate 0.5   # any TrainConfig key applies to every run

The methods (paper, Table III)::

    method      paper's name       replay   guidance (training episodes only)
    baseline    MADRL              per      none
    adaptable   Adaptable MADRL    aper     the configured source (default: the scripted oracle)

Every (method, mode, seed) is one `kbs train` run under ``RUNS_DIR/NAME/`` — itself a runs
directory, so ``kbs query --runs-dir runs/NAME`` and ``kbs explain --runs-dir runs/NAME --run
adaptable-R-s0 --episode 12`` see every run of the experiment, each recorded as it goes.
Re-running the same command continues: finished runs are kept, a killed run resumes from its
last checkpoint. Up to ``workers`` runs train at once (processes; default: one a core), under one
progress bar over the episodes of all runs (each run's metrics.jsonl, polled: it moves an epoch at a time).
With ``--ray`` the same groups of runs are Ray tasks instead (`rl.cluster`): on a local Ray of
``workers`` CPUs, or with ``--address`` on a cluster whose nodes share the runs directory.

What it writes to ``RUNS_DIR/NAME/``:

- ``results.md`` / ``results.json``: Table III (ASR, ASST, ASE, steps to capture) per method and
  mode, mean ± the half-width of the 95% confidence interval over seeds (Student's t, n - 1
  degrees of freedom; `rl.stats.mean_ci`), the paper's figures beside; per-seed values in
  results.json; per mode, adaptable vs baseline by Welch's t test and by the Mann-Whitney U test
  (two-sided p-values, each of the four measures over seeds); the adaptable interface's three
  measures (`rl.report`: environment steps and guidance marks until the test ASR first reaches
  10%, and the training steps with a predator beside the prey).
- ``asr.png`` (test ASR per epoch, mean with a 95% band over seeds clipped to 0-100%; in mode F the capture upper
  bound: the fraction of prey cells where a prey that stands still can be captured at all by the
  predators, `rl.policies.capture_upper_bound`; in mode R no bound is drawn), ``steps.png`` (steps
  to capture per epoch, the same way).
- with ``--convergence``: ``convergence.json``, ``convergence.png`` (Fig 6, `rl.convergence`).
- ``report.md``: the tables and links to the plots.

``--ablation`` (default name ``ablation``, seeds 0-4: 5 seeds to fit the time of ~11 variants)
trains every variant of `ABLATION` (config overrides of the base config, all in that one dict) for
each mode and seed, and writes the same kind of table (``ablation.md``, ``ablation.json``,
``ablation.png``), each variant's p-values vs the baseline variant. A variant whose configuration
is refused (e.g. a combination another part of kbs does not support yet) is listed as skipped
with the reason; one whose runs fail is listed as failed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from kbs.paths import child_dir

from . import cluster
from .config import ConfigError, TrainConfig
from .train import PAPER_TABLE_III

METHODS = {
    "baseline": {"paper": "MADRL (baseline)", "label": "MADRL", "replay": "per", "guided": False},
    "adaptable": {"paper": "Adaptable MADRL", "label": "Adaptable MADRL", "replay": "aper", "guided": True},
}
MEASURES = ("ASR", "ASST", "ASE", "steps_to_capture")
DEFAULT_SEEDS = list(range(10))
DEFAULT_MODES = ["F", "R"]
ABLATION_SEEDS = list(range(5))

_OFF = {"guided_exploration": False, "shaping": False, "salient_tokens": False}
GUIDED = "guided"  #: placeholder in ABLATION for the configured guidance source (default: the oracle)
#: The ablation's variants: config overrides of the base config, each against "baseline".
ABLATION: dict[str, dict] = {
    "baseline": {"doc": "MADRL: PER, no guidance", "set": {"replay": "per", "guidance": "none"}},
    "guided_exploration": {
        "doc": "guided exploration only (PER)",
        "set": {"replay": "per", "guidance": GUIDED, **_OFF, "guided_exploration": True},
    },
    "aper": {"doc": "aPER priority only (boost)", "set": {"replay": "aper", "guidance": GUIDED, **_OFF}},
    "shaping": {
        "doc": "potential-based shaping only (PER)",
        "set": {"replay": "per", "guidance": GUIDED, **_OFF, "shaping": True},
    },
    "salient_tokens": {
        "doc": "salient-cell inputs only (PER)",
        "set": {"replay": "per", "guidance": GUIDED, **_OFF, "salient_tokens": True},
    },
    "all": {
        "doc": "all four together (aPER)",
        "set": {
            "replay": "aper",
            "guidance": GUIDED,
            "guided_exploration": True,
            "shaping": True,
            "salient_tokens": True,
        },
    },
    "adaptable": {
        "doc": "Table III's adaptable method (aPER, guidance, the base config's switches)",
        "set": {"replay": "aper", "guidance": GUIDED},
    },
    "attention": {
        "doc": "baseline with the knowledge attention network",
        "set": {"replay": "per", "guidance": "none", "network": "attention"},
    },
    "uer": {"doc": "baseline with uniform replay (UER)", "set": {"replay": "uniform", "guidance": "none"}},
    "joint": {
        "doc": "baseline with one joint-policy DQN",
        "set": {"replay": "per", "guidance": "none", "agent": "joint"},
    },
    "aper_rank": {
        "doc": "aPER priority only, rank-based variant",
        "set": {"replay": "aper", "guidance": GUIDED, **_OFF, "aper_variant": "rank"},
    },
}
ABLATION_DEFAULT = [k for k, v in ABLATION.items() if v.get("default", True)]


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


def variant_config(base: TrainConfig, variant: str, root: str, mode: str, seed: int) -> TrainConfig:
    """The validated config of one ablation run (ConfigError when the variant's combination is refused)."""
    if variant not in ABLATION:
        raise ConfigError(f"unknown ablation variant {variant!r}: {', '.join(ABLATION)}")
    guidance = base.guidance if base.guidance != "none" else "oracle"
    over = {k: (guidance if v == GUIDED else v) for k, v in ABLATION[variant]["set"].items()}
    cfg = dataclasses.replace(
        base, **over, runs_dir=str(root), seed=int(seed), prey_mode=mode, name=f"{variant}-{mode}-s{seed}"
    )
    return cfg.validate()


TOGETHER = 10
"""Runs an experiment worker trains at once in its one process, their gradient steps stacked
(:func:`rl.train.train_together`): the seeds side by side, as one agent's predators are."""


def _run_many(cfgs: list[TrainConfig], guarded: bool = False) -> list[dict]:
    """Train (or resume, or just read) these runs together in this process; per run its summary,
    per-epoch metrics and wall time (a run trained with others gets an equal share of their wall
    time). ``guarded``: a failure is returned as the run's ``error`` (ablation: one variant's
    failure does not stop the others) instead of raised."""
    os.environ.setdefault("OMP_NUM_THREADS", str(cfgs[0].threads))  # before torch is imported in a worker
    from .report import read_rows
    from .train import Trainer, run_dir, set_threads, train_together

    set_threads(cfgs[0].threads)  # before any work (the trainers set it again)

    def failed(cfg, e):
        if not guarded:
            for t in trainers:  # the group's runs already built let go of their locks and recorders
                t.close()
            raise e
        return {"run": cfg.name, "seed": cfg.seed, "mode": cfg.prey_mode, "error": f"{type(e).__name__}: {e}"}

    out: dict[str, dict] = {}
    trainers, resumed = [], {}
    for cfg in cfgs:
        d = run_dir(cfg)
        try:
            _same_config(cfg, d)
            if not (d / "summary.json").exists():
                resumed[cfg.name] = (d / "checkpoint.pt").exists() or (d / "config.toml").exists()
                trainers.append(Trainer(cfg, resume=resumed[cfg.name], log=lambda *a: None))
        except Exception as e:  # noqa: BLE001 - reported per run when guarded
            out[cfg.name] = failed(cfg, e)
    t0 = time.perf_counter()
    if trainers:
        try:
            train_together(trainers)
        except Exception as e:  # noqa: BLE001 - every run of the group stopped with it
            for t in trainers:
                out[t.cfg.name] = failed(t.cfg, e)
    share = (time.perf_counter() - t0) / max(1, len(trainers))
    for cfg in cfgs:
        if cfg.name in out:
            continue
        d = run_dir(cfg)
        rows = read_rows(d / "metrics.jsonl")
        out[cfg.name] = {
            "run": cfg.name,
            "seed": cfg.seed,
            "mode": cfg.prey_mode,
            "summary": json.loads((d / "summary.json").read_text()),
            "asr": [r["ASR"] for r in rows],
            "steps_per_epoch": [r["steps_to_capture"] for r in rows],
            "seconds": share if cfg.name in resumed else None,
            "resumed": resumed.get(cfg.name, False),
        }
    return [out[c.name] for c in cfgs]


def _run_one(cfg: TrainConfig) -> dict:
    """Train (or resume, or just read) one run; returns its summary, per-epoch metrics and wall time."""
    return _run_many([cfg])[0]


def _run_guarded(cfg: TrainConfig) -> dict:
    """_run_one, a failure returned (ablation: one variant's failure does not stop the others)."""
    return _run_many([cfg], guarded=True)[0]


def _run_many_guarded(cfgs: list[TrainConfig]) -> list[dict]:
    return _run_many(cfgs, guarded=True)


def _same_config(cfg: TrainConfig, d: Path) -> None:
    """A run of this name already there must have been started with this configuration."""
    from .config import load_toml

    if not (d / "config.toml").exists():
        return
    mine, theirs = dataclasses.asdict(cfg), dataclasses.asdict(load_toml(d / "config.toml"))
    # runs_dir says where, not what: the same experiment may be reached by another path; preset is a label
    # (a run started before it defaulted to "defaults" says "paper" for the same keys)
    diff = sorted(
        k for k in mine if k not in ("progress", "tensorboard", "runs_dir", "preset") and mine[k] != theirs.get(k)
    )
    if diff:
        what = ", ".join(f"{k}: {theirs.get(k)!r} there, {mine[k]!r} now" for k in diff[:4])
        raise ConfigError(f"{d} was started with another configuration ({what}); give the experiment another --name")


# ---------------------------------------------------------------------- progress over all runs
class _Progress:
    """One tqdm bar over the episodes of all runs, moved by polling each run's metrics.jsonl (one line an
    epoch): works the same whether the runs train in this process or in workers. Off without a terminal."""

    def __init__(self, cfgs: list[TrainConfig], enabled: bool):
        from .train import run_dir

        self.files = [(run_dir(c) / "metrics.jsonl", c.episodes_per_epoch, c.epochs) for c in cfgs]
        self.total = sum(e * n for _, e, n in self.files)
        self.bar = None
        self._stop = threading.Event()
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total,
                initial=self.done(),  # finished epochs of earlier attempts: done, not part of the rate
                unit="ep",
                desc=f"{len(cfgs)} runs",
                dynamic_ncols=True,
                disable=None,  # no bar without a terminal
            )
            if self.bar.disable:
                self.bar = None
        self._thread = threading.Thread(target=self._poll, daemon=True) if self.bar else None
        if self._thread:
            self._thread.start()

    def done(self) -> int:
        n = 0
        for f, per, epochs in self.files:
            try:
                with open(f, "rb") as fh:
                    n += per * min(epochs, sum(1 for _ in fh))
            except OSError:
                pass
        return n

    def _poll(self):
        while not self._stop.wait(0.5):
            self.update()

    def update(self):
        if self.bar is not None:
            n = self.done()
            if n > self.bar.n:
                self.bar.update(n - self.bar.n)

    def write(self, msg: str, log) -> None:
        if self.bar is not None:
            self.bar.write(msg)
        else:
            log(msg)

    def close(self):
        self._stop.set()
        if self._thread:
            self._thread.join()
        self.update()
        if self.bar is not None:
            self.bar.close()


def _groups(cfgs: list[TrainConfig], workers: int, together: int) -> list[list[TrainConfig]]:
    """The runs in groups of at most ``together`` (each group one process's runs, trained at once),
    at least one group a worker while there are runs enough, sizes as equal as they can be."""
    if together <= 1 or len(cfgs) <= 1:
        return [[c] for c in cfgs]
    n = max(min(workers, len(cfgs)), math.ceil(len(cfgs) / together))
    size = math.ceil(len(cfgs) / n)
    return [cfgs[i : i + size] for i in range(0, len(cfgs), size)]


def _execute(
    cfgs: list[TrainConfig],
    guarded: bool,
    workers: int,
    log,
    progress: bool,
    together: int = TOGETHER,
    pool: cluster.RayPool | None = None,
) -> list[dict]:
    bar = _Progress(cfgs, progress)
    fn = _run_many_guarded if guarded else _run_many

    def say(rs):
        for r in rs:
            if "error" in r:
                bar.write(f"  {r['run']}: failed ({r['error'][:200]})", log)
            else:
                took = f", {r['seconds']:.0f} s" if r.get("seconds") else " (finished before)"
                bar.write(f"  {r['run']}: ASR {r['summary']['ASR']:.1%}{took}", log)

    out = []
    groups = _groups(cfgs, workers, together)
    try:
        if pool is not None:  # Ray tasks, each group's results reported as it finishes
            for rs in pool.run(fn, groups, say):
                out += rs
        elif workers > 1 and len(groups) > 1:
            with ProcessPoolExecutor(max_workers=workers) as ex:
                for f in [ex.submit(fn, g) for g in groups]:
                    rs = f.result()
                    out += rs
                    say(rs)
        else:
            for g in groups:
                rs = fn(g)
                out += rs
                say(rs)
    finally:
        bar.close()
    return out


# ---------------------------------------------------------------------- aggregation
def _curves(mine: list[dict], key: str) -> list[list[float]]:
    n = max((len(r[key]) for r in mine), default=0)
    return [[(float(x) if x is not None else math.nan) for x in r[key]] + [math.nan] * (n - len(r[key])) for r in mine]


def aggregate(results: list[dict], methods, modes, group: str = "method") -> list[dict]:
    """Per (method or variant, mode): each measure's per-seed values, their mean with a 95% t interval, and the
    per-epoch test ASR and steps-to-capture curves (seeds x epochs)."""
    from .stats import mean_ci

    rows = []
    for method in methods:
        for mode in modes:
            mine = sorted(
                (r for r in results if "error" not in r and r["run"].startswith(f"{method}-{mode}-")),
                key=lambda r: r["seed"],
            )
            row = {group: method, "mode": mode, "seeds": len(mine)}
            if group == "method":
                row["paper_name"] = METHODS[method]["paper"]
            for key in MEASURES:
                per_seed = {str(r["seed"]): r["summary"].get(key) for r in mine}
                row[key] = {**mean_ci(per_seed.values()), "per_seed": per_seed}
            row["asr_curves"] = _curves(mine, "asr")
            row["steps_curves"] = _curves(mine, "steps_per_epoch")
            a = np.array(row["asr_curves"], dtype=float)
            row["asr_per_epoch"] = np.nanmean(a, 0).tolist() if a.size else []
            rows.append(row)
    return rows


def compare_rows(rows: list[dict], treated: str, control: str, group: str = "method") -> list[dict]:
    """Per mode and measure: `treated` vs `control` by Welch's t test and Mann-Whitney U over seeds."""
    from .stats import compare

    out = []
    for mode in dict.fromkeys(r["mode"] for r in rows):
        t = next((r for r in rows if r[group] == treated and r["mode"] == mode), None)
        c = next((r for r in rows if r[group] == control and r["mode"] == mode), None)
        if t is None or c is None:
            continue
        for key in MEASURES:
            res = compare(t[key]["per_seed"].values(), c[key]["per_seed"].values())
            out.append({"mode": mode, "measure": key, "treated": treated, "control": control, **res})
    return out


# ---------------------------------------------------------------------- formatting
def format_results(rows: list[dict], title: str, tests: list[dict] | None = None) -> str:
    from .report import fmt_ci, fmt_p

    out = [
        f"# {title}",
        "",
        "| method | mode | seeds | ASR | ASST | ASE | steps to capture | paper: ASR / ASST / ASE |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        p = PAPER_TABLE_III[r["paper_name"]]
        out.append(
            f"| {r['method']} ({METHODS[r['method']]['label']}) | {r['mode']} | {r['seeds']} | "
            f"{fmt_ci(r['ASR'], True)} | {fmt_ci(r['ASST'])} | {fmt_ci(r['ASE'])} | {fmt_ci(r['steps_to_capture'])} | "
            f"{p['ASR']:.1%} / {p['ASST']} / {p['ASE']} |"
        )
    out += [
        "",
        "Mean ± half-width of the 95% confidence interval over seeds (Student's t, n - 1 degrees of freedom); "
        "per-seed values in results.json. A run's ASR is over all its test episodes; ASST and steps to capture "
        "over its successful ones (a seed without one is left out of those means). The paper's figures are on "
        "its own reward scale (Table III) and give no steps to capture.",
    ]
    if tests:
        out += [
            "",
            "## adaptable vs baseline",
            "",
            "| mode | measure | baseline | adaptable | Welch's t test p | Mann-Whitney U p |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for t in tests:
            b = next(r for r in rows if r["method"] == t["control"] and r["mode"] == t["mode"])
            a = next(r for r in rows if r["method"] == t["treated"] and r["mode"] == t["mode"])
            pct = t["measure"] == "ASR"
            out.append(
                f"| {t['mode']} | {t['measure']} | {fmt_ci(b[t['measure']], pct)} | {fmt_ci(a[t['measure']], pct)} | "
                f"{fmt_p(t['welch']['p'])} | {fmt_p(t['mann_whitney']['p'])} |"
            )
        out += [
            "",
            "Two-sided tests over the per-seed values: Welch's unequal-variance t test (scipy.stats.ttest_ind, "
            "equal_var=False) and the Mann-Whitney U test (scipy.stats.mannwhitneyu); '-' where a test is undefined: "
            "Welch's with fewer than two seeds with a value in a group or no variance in both, Mann-Whitney's only "
            "with no value in a group (its p is 1 where every value is equal, and with one seed against one: its "
            "smallest p then).",
        ]
    return "\n".join(out) + "\n"


def format_convergence(summary: dict, cap: int, episodes: int) -> str:
    from .report import fmt_ci

    out = [
        f"## Convergence test (Fig 6): prey fixed (mode F), no step limit (safety cap {cap:,} steps)",
        "",
        "| start | baseline steps | adaptable steps | ratio baseline / adaptable [95% CI] | capped episodes "
        "(baseline, adaptable) | paper |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for place in ("fixed", "random"):
        row = summary[place]
        b, a, r = row.get("baseline"), row.get("adaptable"), row.get("ratio") or {}
        ratio = "-" if r.get("ratio") is None else f"{r['ratio']:.2f}x"
        if r.get("lo") is not None:
            ratio += f" [{r['lo']:.2f}, {r['hi']:.2f}]"
        capped = f"{b['capped'] if b else '-'}/{b['episodes'] if b else '-'}, {a['capped'] if a else '-'}/{a['episodes'] if a else '-'}"
        p = row["paper"]
        out.append(
            f"| {place} | {fmt_ci(b['steps']) if b else '-'} | {fmt_ci(a['steps']) if a else '-'} | {ratio} | "
            f"{capped} | {p['baseline']} vs {p['adaptable']} ({p['ratio']}x) |"
        )
    out += [
        "",
        f"Each seed's trained mode-F model plays {episodes} test episodes per start at its test epsilon "
        "(rl/convergence.py): 'fixed' from one placement per seed (the run's fixed_start.json if it was trained "
        "with one, else drawn per seed with the prey on a capturable cell; the same for both methods), 'random' "
        "from a new placement each episode (prey on a capturable cell). Steps: a seed's mean over its episodes, an "
        "episode that reached the cap counted at the cap (a lower bound); mean ± 95% t half-width over seeds. "
        "Ratio: of the means over seeds, with a percentile bootstrap interval (the seeds of each method resampled, "
        "10,000 times).",
    ]
    return "\n".join(out) + "\n"


def format_ablation(rows: list[dict], tests: list[dict], skipped: dict[str, str], title: str) -> str:
    from .report import fmt_ci, fmt_p

    out = [
        f"# {title}",
        "",
        "| variant | what | mode | seeds | ASR | ASST | ASE | steps to capture | ASR vs baseline: Welch p | "
        "Mann-Whitney p |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        t = next(
            (t for t in tests if t["treated"] == r["variant"] and t["mode"] == r["mode"] and t["measure"] == "ASR"),
            None,
        )
        out.append(
            f"| {r['variant']} | {ABLATION[r['variant']]['doc']} | {r['mode']} | {r['seeds']} | {fmt_ci(r['ASR'], True)} | "
            f"{fmt_ci(r['ASST'])} | {fmt_ci(r['ASE'])} | {fmt_ci(r['steps_to_capture'])} | "
            f"{fmt_p(t['welch']['p']) if t else '-'} | {fmt_p(t['mann_whitney']['p']) if t else '-'} |"
        )
    for v, why in skipped.items():
        out.append(
            f"| {v} | {ABLATION[v]['doc']} | - | 0 | skipped: {why.splitlines()[-1].strip(' -')[:160]} | | | | | |"
        )
    out += [
        "",
        "Mean ± half-width of the 95% t interval over seeds; p-values two-sided, of each variant's per-seed ASR "
        "against the baseline variant's (Welch's t test; Mann-Whitney U). Variants are config overrides of the "
        "base config (rl.experiment.ABLATION); the augmentation's parts act only in guided runs.",
    ]
    return "\n".join(out) + "\n"


def plot(rows: list[dict], path: Path, bounds=None) -> Path | None:
    """Test ASR per epoch per method and mode: mean with a 95% band over seeds (and the capture bound in mode F)."""
    from .report import plot_curves

    return plot_curves(rows, "asr_curves", path, "test ASR (%), 95% band over seeds", 100.0, bounds, (0.0, 1.0))


def _upper_bounds(kb, cfg: TrainConfig, modes) -> dict:
    """Mode F: the fraction of prey cells where a standing prey can be captured at all (random starts)."""
    from .policies import capture_upper_bound

    return {m: capture_upper_bound(kb.rules, cfg.shape, cfg.n_predators)[1] for m in modes if m == "F"}


def _timing(results: list[dict], workers: int) -> dict:
    took = [r["seconds"] for r in results if r.get("seconds") and not r.get("resumed")]
    out = {"runs_trained": len(took), "workers": workers}
    if took:
        mean = float(np.mean(took))
        out.update(mean_run_s=mean, projected_default_s=mean * 40 / workers)
    return out


def _prepare(cfgs: list[TrainConfig], base: TrainConfig, workers: int, log, ray: cluster.RayOptions | None = None):
    from .train import preflight, run_dir

    if ray is not None and base.guidance == "web":
        raise ConfigError("--guidance web serves its page from this process, where the runs must train: drop --ray")
    kb = None
    for c in cfgs:  # refuse a bad or changed configuration before any run starts or any directory is made
        kb = preflight(c, kb)
        _same_config(c, run_dir(c))
    if base.guidance == "web":  # one page for the whole experiment, naming the run being trained
        from .guidance import shared_page

        if workers > 1:
            log("guidance web: the runs train one after another (one person, one page)")
            workers = 1
        logs = [run_dir(c) / "guidance.jsonl" for c in cfgs]  # a resumed experiment's people are numbered on
        log(f"guidance page: {shared_page(base.shape, base.n_predators, base.guide_host, base.guide_port, logs).url}")
    progress = base.progress
    for c in cfgs:
        c.progress = False  # the experiment's one bar instead
    return kb, workers, progress


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _duration(seconds: float) -> str:
    """A projected time as people say it: "40 s", "12 min"."""
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


def run_experiment(
    base: TrainConfig,
    name: str,
    seeds,
    modes,
    methods,
    workers: int = 1,
    log=print,
    *,
    convergence: bool = False,
    convergence_episodes: int | None = None,
    cap: int | None = None,
    threshold: float | None = None,
    together: int = TOGETHER,
    ray: cluster.RayOptions | None = None,
) -> dict:
    """Train (or continue) every (method, mode, seed) run and write the experiment's tables and plots
    under ``base.runs_dir/name/``; ``ray``: the groups of runs as Ray tasks (`rl.cluster`)."""
    from . import convergence as conv
    from . import report

    modes = list(modes)
    if convergence and "F" not in modes:
        log("--convergence tests the mode-F runs: mode F is added")
        modes.append("F")
    cfgs = run_configs(base, name, seeds, modes, methods)
    root = child_dir(base.runs_dir, name, "experiment name")
    kb, workers, progress = _prepare(cfgs, base, workers, log, ray)
    together = 1 if base.guidance == "web" else together  # one person, one page: one run at a time
    headline = (
        f"experiment {name}: {len(cfgs)} runs ({', '.join(methods)} x modes {' '.join(modes)} x seeds "
        f"{' '.join(map(str, seeds))}) in {root}/"
    )
    results, timing, lock = _train_all(cfgs, root, False, workers, log, progress, together, ray, headline)
    with lock:  # held to the end: the results written, no second experiment of this name meanwhile
        rows = aggregate(results, methods, modes)
        tests = compare_rows(rows, "adaptable", "baseline")
        title = f"kbs experiment {name}: preset {base.preset}, {_plural(base.epochs, 'epoch')} x {_plural(base.episodes_per_epoch, 'episode')}"
        text = format_results(rows, title, tests)
        thr = report.THRESHOLD if threshold is None else threshold
        measures = {c.name: report.run_measures(root / c.name, thr) for c in cfgs}
        iface = report.interface_rows(measures, methods, modes)
        text += "\n" + report.format_interface(iface, thr)
        bounds = _upper_bounds(kb, base, modes)
        png = plot(rows, root / "asr.png", bounds)
        steps_png = report.plot_curves(
            rows, "steps_curves", root / "steps.png", "steps to capture (successful test episodes)"
        )
        out = {"table": rows, "tests": tests, "interface": iface, "upper_bound": bounds, "timing": timing}
        images = [("test ASR per epoch", png), ("steps to capture per epoch", steps_png)]
        if convergence:
            cap = conv.CAP if cap is None else cap
            n_ep = conv.EPISODES if convergence_episodes is None else convergence_episodes
            f_runs = [root / c.name for c in cfgs if c.prey_mode == "F"]
            # a run's test is kept from the last time when its model and the test's settings are the same
            cached = root / "convergence.json"
            before = json.loads(cached.read_text()) if cached.exists() else {}
            same = before.get("cap") == cap and before.get("episodes") == n_ep
            kept = {r["run"]: r for r in before.get("runs", []) if same}
            todo = [
                d for d in f_runs if kept.get(d.name, {}).get("model_mtime_ns") != (d / "model.pt").stat().st_mtime_ns
            ]
            log(
                f"convergence test: {len(f_runs)} mode-F runs ({len(todo)} to test), {n_ep} episodes per start, "
                f"cap {cap:,} steps"
            )
            args = [(d, n_ep, cap) for d in todo]
            if workers > 1 and len(args) > 1:
                with ProcessPoolExecutor(max_workers=workers) as ex:
                    fresh = list(ex.map(_evaluate, args))
            else:
                fresh = [_evaluate(a) for a in args]
            kept.update({r["run"]: r for r in fresh})
            per_run = [kept[d.name] for d in f_runs]
            summary = conv.summarize(per_run, methods)
            (root / "convergence.json").write_text(
                json.dumps({"cap": cap, "episodes": n_ep, "summary": summary, "runs": per_run}, indent=1)
            )
            ctext = format_convergence(summary, cap, n_ep)
            text += "\n" + ctext
            cpng = report.plot_convergence(summary, root / "convergence.png", cap)
            images.append(("Fig 6: steps to capture, no step limit", cpng))
            out["convergence"] = summary
        if timing.get("runs_trained"):
            text += (
                f"\nTime: {timing['runs_trained']} runs trained here, {timing['mean_run_s']:.0f} s a run on average with "
                f"{workers} at once; the default experiment (40 runs) would take about "
                f"{_duration(timing['projected_default_s'])} at this budget.\n"
            )
        (root / "results.md").write_text(text)
        (root / "results.json").write_text(
            json.dumps(
                {
                    "runs": results,
                    "table": rows,
                    "tests": tests,
                    "interface": iface,
                    "upper_bound": bounds,
                    "timing": timing,
                },
                indent=1,
            )
        )
        report.write_report(root, title, [text], images)
        return {**out, "text": text, "plot": png, "dir": root, "images": [p for _, p in images if p]}


def _evaluate(args) -> dict:
    from .convergence import evaluate_run

    d, n, cap = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from .train import set_threads

    set_threads(1)
    d = Path(d)
    return {**evaluate_run(d, episodes=n, cap=cap), "model_mtime_ns": (d / "model.pt").stat().st_mtime_ns}


def _train_all(cfgs, root: Path, guarded: bool, workers: int, log, progress: bool, together: int, ray, headline: str):
    """Train (or continue) the runs, here or as Ray tasks: ``(results, timing, lock)``, the experiment
    directory's lock still held (the caller writes the results holding it). A cluster that does not
    answer fails before any directory is made."""
    from kbs.records.runlock import lock_run

    with cluster.session(ray, workers) as pool:
        root.mkdir(parents=True, exist_ok=True)
        # one experiment of a name at a time (exit 9); its runs are each locked by their trainer too
        lock = lock_run(root, "running", kind="experiment", then="running the same command again continues it")
        workers = pool.slots if pool is not None else workers
        log(f"{headline}, {_at_once(workers, together, len(cfgs))}{_on(pool)}")
        t0 = time.perf_counter()
        try:
            results = _execute(cfgs, guarded, workers, log, progress, together, pool)
        except BaseException:
            lock.release()
            raise
        return results, {**_timing(results, workers), "wall_s": time.perf_counter() - t0}, lock


def _on(pool: cluster.RayPool | None) -> str:
    return "" if pool is None else " as Ray tasks"


def _at_once(workers: int, together: int, n: int) -> str:
    groups = _groups([None] * n, workers, together)  # type: ignore[list-item]
    if len(groups) == n:
        return f"{workers} at once"
    return (
        f"{_plural(len(groups), 'group')} of up to {max(map(len, groups))} trained together, "
        f"{min(workers, len(groups))} at once"
    )


def run_ablation(
    base: TrainConfig,
    name: str,
    seeds,
    modes,
    variants=None,
    workers: int = 1,
    log=print,
    together: int = TOGETHER,
    ray: cluster.RayOptions | None = None,
) -> dict:
    """Every variant of ABLATION (or `variants`) x modes x seeds; the table and plot vs the baseline variant."""
    from . import report

    variants = list(variants or ABLATION_DEFAULT)
    if "baseline" not in variants:
        variants.insert(0, "baseline")
    for v in variants:
        if v not in ABLATION:
            raise ConfigError(f"unknown ablation variant {v!r}: {', '.join(ABLATION)}")
    if not seeds or not modes:
        raise ConfigError("an ablation needs at least one seed and one mode")
    root = child_dir(base.runs_dir, name, "experiment name")
    from .train import preflight

    cfgs, skipped, kb = [], {}, None
    for v in variants:  # a variant refused by the config or the rules is skipped, with the reason
        try:
            mine = [variant_config(base, v, str(root), m, s) for m in modes for s in seeds]
            for c in mine:
                kb = preflight(c, kb)
            cfgs += mine
        except ConfigError as e:
            if v == "baseline":
                raise
            skipped[v] = str(e)
    _, workers, progress = _prepare(cfgs, base, workers, log, ray)
    together = 1 if base.guidance == "web" else together
    for v, why in skipped.items():
        log(f"  {v}: skipped ({why.splitlines()[-1].strip(' -')})")
    headline = (
        f"ablation {name}: {len(cfgs)} runs ({len(variants) - len(skipped)} variants x modes {' '.join(modes)} "
        f"x seeds {' '.join(map(str, seeds))}) in {root}/"
    )
    results, timing, lock = _train_all(cfgs, root, True, workers, log, progress, together, ray, headline)
    with lock:  # held to the end: the results written, no second experiment of this name meanwhile
        ran = [v for v in variants if v not in skipped]
        rows = [r for r in aggregate(results, ran, modes, group="variant") if r["seeds"]]
        failed = {r["run"]: r["error"] for r in results if "error" in r}
        for v in ran:
            if not any(r["variant"] == v for r in rows):
                skipped[v] = "failed: " + next(e for k, e in failed.items() if k.startswith(f"{v}-"))
        tests = [t for v in ran if v != "baseline" for t in compare_rows(rows, v, "baseline", group="variant")]
        title = f"kbs experiment --ablation {name}: preset {base.preset}, {_plural(base.epochs, 'epoch')} x {_plural(base.episodes_per_epoch, 'episode')}"
        text = format_ablation(rows, tests, skipped, title)
        png = report.plot_ablation(rows, root / "ablation.png")
        (root / "ablation.md").write_text(text)
        (root / "ablation.json").write_text(
            json.dumps(
                {
                    "runs": results,
                    "table": rows,
                    "tests": tests,
                    "skipped": skipped,
                    "variants": {v: ABLATION[v] for v in variants},
                    "timing": timing,
                },
                indent=1,
            )
        )
        report.write_report(root, title, [text], [("ASR per variant", png)])
        return {"table": rows, "tests": tests, "skipped": skipped, "text": text, "plot": png, "dir": root}
