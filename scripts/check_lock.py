"""Check that requirements.lock pins what pyproject.toml asks for: `python scripts/check_lock.py`.

Every direct dependency of the project (its core list and every extra) must be pinned in the
lock with `==`, at a version its specifier in pyproject.toml admits. Exits 1 with one line per
disagreement and the command that refreshes the lock; nothing is installed or fetched.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

try:
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    from packaging.version import Version
except ImportError:  # a bare interpreter: pip vendors the same library
    from pip._vendor.packaging.requirements import Requirement  # type: ignore[no-redef]
    from pip._vendor.packaging.utils import canonicalize_name  # type: ignore[no-redef]
    from pip._vendor.packaging.version import Version  # type: ignore[no-redef]

ROOT = Path(__file__).resolve().parents[1]
REFRESH = "bash scripts/lock"


def read_lock(path: Path) -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)(\[[^\]]*\])?==([^\s;]+)(\s*;.*)?", line)
        if not m:
            raise SystemExit(f"{path}:{n}: not a `name==version` pin: {line!r}; regenerate it with `{REFRESH}`")
        pins[canonicalize_name(m.group(1))] = Version(m.group(3))
    return pins


def main() -> int:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lock_path = ROOT / "requirements.lock"
    if not lock_path.exists():
        print(f"ERROR: {lock_path} is missing; create it with `{REFRESH}`", file=sys.stderr)
        return 1
    pins = read_lock(lock_path)
    wanted = [("dependencies", r) for r in project.get("dependencies", [])]
    for extra, reqs in project.get("optional-dependencies", {}).items():
        wanted += [(f"[{extra}]", r) for r in reqs]
    problems = []
    for where, text in wanted:
        req = Requirement(text)
        name = canonicalize_name(req.name)
        if name == "kbs":
            continue
        if name not in pins:
            problems.append(f"{req.name} ({where} in pyproject.toml) is not pinned in requirements.lock")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(
                f"{req.name}: requirements.lock pins {pins[name]}, which pyproject.toml's {where} "
                f"'{req.specifier}' does not admit"
            )
    if problems:
        print("ERROR: requirements.lock and pyproject.toml disagree:", file=sys.stderr)
        for p in problems:
            print(f"  - {p}", file=sys.stderr)
        print(f"refresh the lock with `{REFRESH}` and commit it", file=sys.stderr)
        return 1
    print(f"requirements.lock: {len(pins)} pins agree with pyproject.toml ({len(wanted)} direct requirements)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
