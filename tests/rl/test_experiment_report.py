"""`kbs experiment` at a tiny budget: Table III with intervals and tests, the interface's measures, the
convergence test (Fig 6) on trained models with no step limit, the ablation's variants, report.md and plots."""

import dataclasses
import json

import pytest

from rl.config import ConfigError, TrainConfig, load_toml
from rl.convergence import capturable_cells, evaluate_run, summarize
from rl.experiment import ABLATION, run_ablation, run_experiment, variant_config
from rl.report import run_measures
from rl.train import train

PNG = b"\x89PNG\r\n\x1a\n"


def tiny(runs_dir, **kw) -> TrainConfig:
    base = load_toml("paper")
    kw = {"record": False, **kw}
    return dataclasses.replace(
        base,
        runs_dir=str(runs_dir),
        grid_size=6,
        epochs=2,
        episodes_per_epoch=4,
        train_episodes=2,
        max_steps=25,
        replay_size=4000,
        batch_size=16,
        learning_starts=16,
        gradient_steps=1,
        tensorboard=False,
        progress=False,
        **kw,
    )


@pytest.fixture(scope="module")
def guided_run(tmp_path_factory):
    """A finished, recorded, guided mode-F run whose model sees salient-cell inputs."""
    d = tmp_path_factory.mktemp("runs")
    cfg = tiny(d, name="g", prey_mode="F", guidance="oracle", replay="aper", salient_tokens=True, record=True)
    run = train(cfg, log=lambda *a: None)
    return run.dir


def test_tiny_experiment_table_tests_report_and_plots(tmp_path):
    out = run_experiment(
        tiny(tmp_path), "e", [0, 1], ["F"], ["baseline", "adaptable"], workers=1, log=lambda *a: None,
        convergence=True, convergence_episodes=3, cap=150,
    )  # fmt: skip
    root = tmp_path / "e"
    text = out["text"]
    assert "| baseline (MADRL) | F | 2 |" in text and "| adaptable (Adaptable MADRL) | F | 2 |" in text
    assert "95% confidence interval" in text and "Welch's t test p" in text and "Mann-Whitney U p" in text
    res = json.loads((root / "results.json").read_text())
    row = next(r for r in res["table"] if r["method"] == "baseline")
    summaries = {r["run"]: r["summary"] for r in res["runs"]}
    # per-seed values are the runs' own; the mean and the interval are over them
    assert row["ASR"]["per_seed"] == {s: summaries[f"baseline-F-s{s}"]["ASR"] for s in ("0", "1")}
    assert row["ASE"]["n"] == 2 and row["ASE"]["lo"] <= row["ASE"]["mean"] <= row["ASE"]["hi"]
    ase = [t for t in res["tests"] if t["mode"] == "F" and t["measure"] == "ASE"][0]
    assert 0.0 <= ase["welch"]["p"] <= 1.0 and 0.0 <= ase["mann_whitney"]["p"] <= 1.0
    assert res["upper_bound"]["F"] == pytest.approx(20 / 36)  # the 20 boundary cells of a 6x6 grid
    assert {r["method"] for r in res["interface"]} == {"baseline", "adaptable"}
    conv = json.loads((root / "convergence.json").read_text())
    assert conv["cap"] == 150 and len(conv["runs"]) == 4
    assert "Convergence test (Fig 6)" in text and "8.33x" in text
    report = (root / "report.md").read_text()
    for png in ("asr.png", "steps.png", "convergence.png"):
        assert f"]({png})" in report
        assert (root / png).read_bytes()[:8] == PNG
    assert (root / "results.md").read_text() == text
    assert "| F | ASR |" in report
    # again: nothing is retrained or retested (the models did not change), the same tables come out
    logged = []
    again = run_experiment(
        tiny(tmp_path), "e", [0, 1], ["F"], ["baseline", "adaptable"], workers=1, log=logged.append,
        convergence=True, convergence_episodes=3, cap=150,
    )  # fmt: skip
    assert any("(0 to test)" in x for x in logged) and sum("finished before" in x for x in logged) == 4
    assert text.startswith(again["text"]) and "Time:" in text and "Time:" not in again["text"]
    assert json.loads((root / "convergence.json").read_text()) == conv


def test_convergence_has_no_step_limit_but_the_cap(guided_run, rules):
    out = evaluate_run(guided_run, episodes=4, cap=400)
    for place in ("fixed", "random"):
        r = out[place]
        assert len(r["steps"]) == 4 and max(r["steps"]) <= 400
        assert r["n_capped"] == sum(not c and s == 400 for c, s in zip(r["captured"], r["steps"]))
    steps = out["fixed"]["steps"] + out["random"]["steps"]
    assert max(steps) > 100  # past the game's step limit (25 in training here, 100 in the ontology)
    # the fixed placement: prey on a capturable cell, predators elsewhere, stated
    p = out["fixed"]["placement"]
    assert tuple(p["prey"][0]) in capturable_cells(rules, (6, 6), 3)
    assert "drawn for seed 0" in out["fixed"]["placement_source"]
    assert evaluate_run(guided_run, episodes=4, cap=400) == out  # seeded: deterministic
    s = summarize([{**out, "run": "adaptable-F-s0"}], methods=("adaptable",))
    assert s["fixed"]["adaptable"]["capped"] == out["fixed"]["n_capped"]


def test_interface_measures_from_the_run_files(guided_run):
    from rl.report import read_rows

    m = run_measures(guided_run, threshold=0.0)  # every epoch reaches 0: the first does
    rows = [json.loads(x) for x in (guided_run / "metrics.jsonl").read_text().splitlines()]
    assert m["epoch_reached"] == 1 and m["env_steps_to_threshold"] == rows[0]["train_steps"]
    marks = [json.loads(x) for x in (guided_run / "guidance.jsonl").read_text().splitlines()]
    assert m["marks_total"] == sum(len(r["cells"]) for r in marks) > 0
    assert 0 < m["marks_to_threshold"] < m["marks_total"]  # epoch 1 of 2
    total_train_steps = sum(r["train_steps"] for r in rows)
    assert 0 <= m["prey_observations_to_threshold"] <= m["prey_observations"] <= total_train_steps
    # the trainer's own count (metrics.jsonl) is the one the recording journal gives
    from rl.report import _prey_observations

    train = {i + 1 for i, r in enumerate(read_rows(guided_run / "episodes.jsonl")) if r["kind"] == "train"}
    from_journal = _prey_observations(guided_run, 1, m["epoch_reached"], train)
    assert from_journal["prey_observations"] == m["prey_observations"] > 0
    assert from_journal["prey_observations_to_threshold"] == m["prey_observations_to_threshold"]
    never = run_measures(guided_run, threshold=1.01)
    assert never["epoch_reached"] is None and never["env_steps_to_threshold"] is None
    assert never["marks_to_threshold"] is None


def test_ablation_variants_are_valid_configs(tmp_path):
    base = TrainConfig(runs_dir=str(tmp_path))
    for v in ABLATION:
        cfg = variant_config(base, v, str(tmp_path), "F", 3)
        assert cfg.name == f"{v}-F-s3" and cfg.seed == 3 and cfg.prey_mode == "F"
        for k, want in ABLATION[v]["set"].items():
            assert getattr(cfg, k) == (want if want != "guided" else "oracle")
    assert variant_config(base, "baseline", str(tmp_path), "F", 0).guidance == "none"
    with pytest.raises(ConfigError, match="unknown ablation variant"):
        variant_config(base, "clever", str(tmp_path), "F", 0)


def test_tiny_ablation_table_and_plot(tmp_path):
    out = run_ablation(tiny(tmp_path), "a", [0, 1], ["R"], ["uer", "attention"], workers=1, log=lambda *a: None)
    names = [r["variant"] for r in out["table"]]
    assert names[:2] == ["baseline", "uer"]
    assert "attention" in names and not out["skipped"]  # the attention network trains with every token kind
    t = [t for t in out["tests"] if t["treated"] == "uer" and t["measure"] == "ASE"][0]
    assert t["control"] == "baseline" and 0.0 <= t["welch"]["p"] <= 1.0
    assert "| uer |" in out["text"] and "Welch p" in out["text"]
    root = tmp_path / "a"
    assert (root / "ablation.png").read_bytes()[:8] == PNG and "](ablation.png)" in (root / "report.md").read_text()
    assert json.loads((root / "ablation.json").read_text())["variants"]["uer"]["set"]["replay"] == "uniform"


def test_an_experiment_trained_in_groups_equals_one_trained_run_by_run(tmp_path):
    """--together (the default: each worker trains its runs at once, their gradient steps stacked)
    gives the table run by run gives, per seed; two workers split the runs into two groups."""
    kw = dict(seeds=[0, 1, 2], modes=["R"], methods=["baseline", "adaptable"], log=lambda *a: None)
    one = run_experiment(tiny(tmp_path / "one"), "e", workers=1, together=1, **kw)
    grouped = run_experiment(tiny(tmp_path / "grouped"), "e", workers=2, together=10, **kw)
    from rl.experiment import _groups

    assert [len(g) for g in _groups(list(range(6)), 2, 10)] == [3, 3]  # one group a worker
    assert [len(g) for g in _groups(list(range(40)), 2, 10)] == [10] * 4
    assert [len(g) for g in _groups(list(range(6)), 2, 1)] == [1] * 6
    for a, b in zip(one["table"], grouped["table"]):
        for m in ("ASR", "ASST", "ASE", "steps_to_capture"):
            assert a[m]["per_seed"] == b[m]["per_seed"], m
        assert a["asr_curves"] == b["asr_curves"]


def test_counts_and_durations_read_as_people_say_them():
    from kbs.paths import PathEscapeError, check_name
    from rl.experiment import _duration, _plural

    assert (_plural(1, "epoch"), _plural(10, "epoch"), _plural(1, "group")) == ("1 epoch", "10 epochs", "1 group")
    assert (_duration(40), _duration(89.4), _duration(600)) == ("40 s", "89 s", "10 min")
    with pytest.raises(PathEscapeError, match="an experiment name is one directory name"):
        check_name("a/../b", "experiment name")


def test_a_run_started_under_another_preset_label_continues(tmp_path):
    """preset only labels a config: a run whose config.toml says "paper" for the same keys (started
    before configs without a preset file were labelled "defaults") is the same run; another key is not."""
    import dataclasses

    from rl.config import ConfigError, TrainConfig, to_toml
    from rl.experiment import _same_config

    cfg = TrainConfig(epochs=1)
    (tmp_path / "config.toml").write_text(to_toml(dataclasses.replace(cfg, preset="paper")))
    _same_config(cfg, tmp_path)
    with pytest.raises(ConfigError, match="epochs: 1 there, 2 now"):
        _same_config(dataclasses.replace(cfg, epochs=2), tmp_path)


def test_curve_panels_clip_the_band_and_keep_the_epochs_without_values():
    """asr.png: two seeds' t band of a test ASR of 0 and 25% reached 12.5% +- 159%, drawn up to 171%;
    steps.png with no successful test episode had an x axis of -0.045..0.045 'epochs'."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rl.report import _curves_panel

    nan = float("nan")
    rows = [
        {"mode": "R", "method": "baseline", "seeds": 2, "asr": [[0.0, 0.0, 0.0], [0.0, 0.25, 0.0]]},
        {"mode": "R", "method": "adaptable", "seeds": 2, "asr": [[nan, nan, nan], [nan, nan, nan]]},
    ]
    fig, (ax, empty) = plt.subplots(1, 2)
    _curves_panel(ax, rows, "asr", "R", 100.0, None, (0.0, 1.0))
    band = ax.collections[0].get_paths()[0].vertices[:, 1]
    assert band.max() == pytest.approx(100.0) and band.min() == 0.0  # the t interval itself: -146% .. 171%
    assert ax.get_xlim() == (0.5, 3.5) and not ax.texts
    _curves_panel(empty, rows[1:], "asr", "R", 1.0, None, (0.0, None))
    assert empty.get_xlim() == (0.5, 3.5)  # every epoch, though none has a value
    assert [int(t) for t in empty.get_xticks() if 1 <= t <= 3] == [1, 2, 3]
    assert empty.texts[0].get_text() == "no epoch has a value"
    plt.close(fig)


def test_ablation_error_bars_stay_within_0_and_100_percent():
    from rl.report import _yerr
    from rl.stats import mean_ci

    ci = mean_ci([0.0, 0.25])  # the t interval: 12.5% +- 159%
    assert _yerr(ci, 0.0, 1.0, 100.0) == [[pytest.approx(12.5)], [pytest.approx(87.5)]]
    assert _yerr(mean_ci([0.5]), 0.0, 1.0) is None
