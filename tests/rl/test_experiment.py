"""`kbs experiment`: both methods side by side through the real command line, recorded, resumable."""

import json
import subprocess
import sys

from kbs.records.directory import open_runs

TINY = [
    "--grid-size",
    "5",
    "--epochs",
    "2",
    "--episodes-per-epoch",
    "4",
    "--train-episodes",
    "2",
    "--max-steps",
    "25",
    "--no-progress",
    "--no-tensorboard",
    "--replay-size",
    "4000",
    "--batch-size",
    "16",
    "--learning-starts",
    "16",
]


def kbs_experiment(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "kbs", "experiment", *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def test_experiment_runs_both_methods_records_them_and_continues(tmp_path):
    out = kbs_experiment(
        "--runs-dir", str(tmp_path), "--name", "e", "--seeds", "0", "1", "--modes", "R", *TINY, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    root = tmp_path / "e"
    names = sorted(p.name for p in root.iterdir() if p.is_dir())
    assert names == ["adaptable-R-s0", "adaptable-R-s1", "baseline-R-s0", "baseline-R-s1"]
    assert "| baseline (MADRL) | R | 2 |" in out.stdout and "| adaptable (Adaptable MADRL) | R | 2 |" in out.stdout
    assert (root / "results.md").read_text() in out.stdout and (root / "asr.png").stat().st_size > 5000
    res = json.loads((root / "results.json").read_text())
    by = {r["run"]: r for r in res["runs"]}
    for n in names:
        summary = json.loads((root / n / "summary.json").read_text())
        assert by[n]["summary"]["ASR"] == summary["ASR"]
    cfg = (root / "adaptable-R-s0" / "config.toml").read_text()
    assert 'replay = "aper"' in cfg and 'guidance = "oracle"' in cfg
    assert 'replay = "per"' in (root / "baseline-R-s0" / "config.toml").read_text()
    # every episode of every run is recorded; guidance only in the adaptable runs' training episodes
    runs = open_runs(root)
    eps = dict(
        runs.query(
            "SELECT ?n (COUNT(?e) AS ?k) { ?r run:runName ?n . ?e run:inRun ?r ; a run:Episode } GROUP BY ?n"
        ).values()
    )
    assert eps == {n: 8 for n in names}
    cells = dict(
        runs.query(
            "SELECT ?n (COUNT(?c) AS ?k) { ?r run:runName ?n . ?e run:inRun ?r . "
            "?s run:inEpisode ?e ; run:salientCell ?c } GROUP BY ?n"
        ).values()
    )
    assert set(cells) == {"adaptable-R-s0", "adaptable-R-s1"} and min(cells.values()) > 0
    runs.close()
    # the same command again: nothing is retrained, the same table comes out
    stamp = (root / "baseline-R-s0" / "summary.json").stat().st_mtime_ns
    again = kbs_experiment(
        "--runs-dir", str(tmp_path), "--name", "e", "--seeds", "0", "1", "--modes", "R", *TINY, cwd=tmp_path
    )
    assert again.returncode == 0, again.stderr
    assert (root / "baseline-R-s0" / "summary.json").stat().st_mtime_ns == stamp
    assert (root / "results.md").read_text() in again.stdout
    # a changed configuration under the same name is refused before any work
    changed = kbs_experiment(
        "--runs-dir",
        str(tmp_path),
        "--name",
        "e",
        "--seeds",
        "0",
        "--modes",
        "R",
        *TINY,
        "--gamma",
        "0.9",
        cwd=tmp_path,
    )
    assert changed.returncode == 2 and "another configuration" in changed.stderr and "gamma" in changed.stderr


def test_experiment_refuses_bad_input(tmp_path):
    out = kbs_experiment("--runs-dir", str(tmp_path), "--methods", "baseline", "clever", cwd=tmp_path)
    assert out.returncode == 2 and "unknown method 'clever'" in out.stderr
    out = kbs_experiment("--runs-dir", str(tmp_path), "--workers", "0", cwd=tmp_path)
    assert out.returncode == 2 and "--workers" in out.stderr
    out = kbs_experiment("--help", cwd=tmp_path)
    assert out.returncode == 0 and "methods side by side" in out.stdout and "paper preset" in out.stdout


def test_experiment_refuses_a_flag_of_the_other_kind_of_experiment(tmp_path):
    """--variants without --ablation, --cap or --convergence-episodes without --convergence, --methods or
    --threshold with --ablation were ignored: the runs were not the ones asked for, and nothing said so."""
    for flags, says in (
        (["--variants", "uer"], "--variants is the ablation's: add --ablation"),
        (["--cap", "5"], "--cap is the convergence test's: add --convergence"),
        (["--convergence-episodes", "3"], "--convergence-episodes is the convergence test's"),
        (["--ablation", "--methods", "baseline"], "--methods is not the ablation's"),
        (["--ablation", "--threshold", "0.2"], "--threshold is not the ablation's"),
    ):
        out = kbs_experiment("--runs-dir", str(tmp_path), "--seeds", "0", *flags, *TINY, cwd=tmp_path)
        assert out.returncode == 2 and says in out.stderr and "it would be ignored here" in out.stderr, flags
    assert not list(tmp_path.iterdir())  # refused before any run started


def test_one_experiment_of_a_name_at_a_time(tmp_path):
    """While an experiment runs (its directory's lock held, here by this process), the same experiment
    started again is refused at once (exit 9) before it trains or writes a run."""
    from kbs.records.runlock import lock_run

    (tmp_path / "e").mkdir()
    with lock_run(tmp_path / "e", "running", kind="experiment"):
        out = kbs_experiment(
            "--runs-dir", str(tmp_path), "--name", "e", "--seeds", "0", "--modes", "R", "--methods", "baseline",
            *TINY, cwd=tmp_path,
        )  # fmt: skip
    assert out.returncode == 9, out.stderr
    assert "experiment 'e'" in out.stderr and "being written by another process" in out.stderr
    assert "running the same command again continues it" in out.stderr and "Traceback" not in out.stderr
    assert [p.name for p in (tmp_path / "e").iterdir()] == ["train.lock"]
