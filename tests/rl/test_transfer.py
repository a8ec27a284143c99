"""Transfer: a model trained on one task starts another (grid size and number of predators)."""

import json
import subprocess
import sys

BASE = [
    "--prey-mode",
    "R",
    "--lr",
    "1e-3",
    "--no-progress",
    "--no-tensorboard",
    "--no-record",
    "--replay-size",
    "20000",
    "--batch-size",
    "32",
    "--learning-starts",
    "64",
    "--target-update",
    "100",
    "--eps-steps",
    "300",
    "--max-steps",
    "40",
    "--parallel-envs",
    "8",
]


def train(tmp_path, *args):
    out = subprocess.run(
        [sys.executable, "-m", "kbs", "train", "--runs-dir", str(tmp_path), *BASE, *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    return [
        json.loads(x)
        for x in (tmp_path / args[args.index("--name") + 1] / "metrics.jsonl").read_text().split("\n")
        if x
    ]


def test_transferred_agents_beat_fresh_ones_early(tmp_path):
    # the MLP's observation is normalised by the grid size, so a model trained on 6x6 plays 8x8
    train(
        tmp_path,
        "--name",
        "source",
        "--grid-size",
        "6",
        "--epochs",
        "5",
        "--episodes-per-epoch",
        "12",
        "--train-episodes",
        "6",
        "--seed",
        "0",
    )
    target = [
        "--grid-size",
        "8",
        "--epochs",
        "1",
        "--episodes-per-epoch",
        "41",
        "--train-episodes",
        "1",
        "--seed",
        "1",
        "--eps-start",
        "0.1",
    ]
    fresh = train(tmp_path, "--name", "fresh", *target)[0]
    moved = train(tmp_path, "--name", "moved", "--init-from", "source", *target)[0]
    assert moved["ASR"] >= fresh["ASR"] and moved["ASE"] > fresh["ASE"] + 20, (moved, fresh)
    # an MLP cannot take another observation width (4 predators see more): a clear error, not a crash
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "kbs",
            "train",
            "--runs-dir",
            str(tmp_path),
            "--name",
            "bad",
            "--init-from",
            "source",
            "--grid-size",
            "8",
            "--n-predators",
            "4",
            "--epochs",
            "1",
            "--no-progress",
            "--no-record",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert out.returncode == 2 and "attention" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "bad").exists()
