"""The install: the lock agrees with pyproject.toml, and an installed wheel (not the checkout) runs."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _check_lock(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(root / "scripts" / "check_lock.py")], capture_output=True, text=True, timeout=60
    )


def test_lock_agrees_with_pyproject():
    res = _check_lock(ROOT)
    assert res.returncode == 0, res.stderr
    assert "agree with pyproject.toml" in res.stdout


def test_lock_that_disagrees_is_refused_with_the_refresh_command(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "check_lock.py", tmp_path / "scripts")
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    lock = (ROOT / "requirements.lock").read_text()
    # numpy pinned outside pyproject's range, and rdflib dropped from the lock
    bad = "\n".join(
        "numpy==1.0.0" if line.startswith("numpy==") else line
        for line in lock.splitlines()
        if not line.startswith("rdflib==")
    )
    (tmp_path / "requirements.lock").write_text(bad + "\n")
    res = _check_lock(tmp_path)
    assert res.returncode == 1
    assert "numpy: requirements.lock pins 1.0.0" in res.stderr
    assert "rdflib (dependencies in pyproject.toml) is not pinned" in res.stderr
    assert "bash scripts/lock" in res.stderr


def test_every_package_is_listed_for_the_wheel():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("kbs", "rl", "explain")
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The project built as a wheel and unpacked into a folder of its own (deps from this venv)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy without the build's side effects on the checkout (build/, egg-info)
    shutil.copytree(
        ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "runs", "build", "*.egg-info", "__pycache__")
    )
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp), str(src)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = tmp.glob("kbs-*.whl")
    site = tmp / "site"
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        z.extractall(site)
    return site, names


def test_wheel_ships_ontologies_and_presets(installed):
    _, names = installed
    for f in ("action.owl", "state.owl", "pursuit.owl", "run.owl"):
        assert f"kbs/_ontologies/{f}" in names
    assert "kbs/_presets/paper.toml" in names and "kbs/_presets/strong.toml" in names
    assert "kbs/_presets/queries/asr_per_epoch.rq" in names
    assert "kbs/owlapi/OwlCheck.java" in names


def test_installed_kbs_finds_its_ontologies_and_presets_from_any_directory(installed, tmp_path):
    site, _ = installed
    env = {k: v for k, v in os.environ.items() if k not in ("KBS_ONTOLOGIES", "PYTHONPATH")}
    env["PYTHONPATH"] = str(site)  # the unpacked wheel comes before the checkout's editable install
    env["KBS_CACHE_DIR"] = str(tmp_path / "cache")
    code = (
        "import kbs, kbs.data, rl.config, pathlib;"
        "print(pathlib.Path(kbs.__file__).parent);"
        "print(kbs.data.shipped_ontology_dir());"
        "print(rl.config.load_toml('paper').preset);"
        "print(kbs.load().rules.action_names)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    pkg, onto, preset, actions = res.stdout.strip().splitlines()[-4:]
    assert Path(pkg).is_relative_to(site) and Path(onto).is_relative_to(site), res.stdout
    assert preset == "paper" and "'up'" in actions and "'stay'" in actions
