"""Check OWL files with the OWL API, the parser Protégé uses.

owlready2 and rdflib accept RDF/XML that the OWL API (and so Protégé) parses
differently: triples it cannot turn into axioms are dropped ("unparsed
triples"), and constructs outside OWL 2 DL are flagged as profile violations.
This module runs ``kbs/owlapi/OwlCheck.java`` against the Debian package
``libowlapi-java`` (OWL API 5.1.x) to catch both.

    >>> from kbs.owlapi_check import check_files
    >>> [r.ok for r in check_files(["ontologies/action.owl"])]

The Java source is compiled once per content hash into
``$KBS_CACHE_DIR/owlapi/<hash>/`` (default ``~/.cache/kbs/owlapi/<hash>/``);
each check_files() call is one JVM run, about a second.

Classpath: ``/usr/share/java/owlapi-distribution.jar`` (the aggregate of all
OWL API modules) plus every jar in ``/usr/share/java`` installed by the
packages that ``libowlapi-java`` depends on (read with ``dpkg-query``), plus
``libjsonld-java``; of the slf4j jars only ``slf4j-api`` and the
``slf4j-jdk14`` binding are used (OwlCheck reads the parser's log through
java.util.logging). Without dpkg a fixed list of jar names is used instead.
``KBS_OWLAPI_CLASSPATH`` overrides all of this.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "FileReport",
    "OwlApiError",
    "OwlApiUnavailable",
    "check_files",
    "owlapi_classpath",
]

JAVA_SOURCE = Path(__file__).resolve().parent / "owlapi" / "OwlCheck.java"
JAVA_MAIN_CLASS = "OwlCheck"
JAVA_DIR = Path("/usr/share/java")

INSTALL_HINT = (
    "install the Debian package libowlapi-java and a JDK "
    "(as root: apt-get update && apt-get install -y --no-install-recommends "
    "libowlapi-java default-jdk-headless)"
)

# Packages whose jars make up the classpath besides owlapi-distribution.jar:
# libowlapi-java's own Depends (read from dpkg at run time) plus these.
_EXTRA_PACKAGES = ("libjsonld-java",)
# Jar names (without .jar) used when dpkg-query is not available: the
# libowlapi-java dependencies of Debian 12. Each entry may be a glob.
_FALLBACK_JARS = (
    "atinject-jsr330-api",
    "caffeine",
    "commons-codec",
    "commons-io",
    "commons-logging",
    "commons-rdf-api",
    "commons-rdf-simple",
    "commons-rdf-jsonld-java",
    "guava",
    "hppcrt",
    "httpclient",
    "httpcore",
    "jackson-annotations",
    "jackson-core",
    "jackson-databind",
    "jsonld-java",
    "jsr305",
    "rdf4j-*",
    "slf4j-api",
    "slf4j-jdk14",
    "xz",
)
# Jars that OwlCheck cannot run without (checked in either mode).
_REQUIRED_JARS = ("guava", "caffeine", "commons-rdf-api", "slf4j-api", "slf4j-jdk14", "rdf4j-model-api")
_SLF4J_KEEP = {"slf4j-api", "slf4j-jdk14"}
# slf4j bindings and bridges other than the ones kept: more than one binding
# on the classpath makes slf4j pick one at random; bridges can loop.
_SLF4J_DROP_PREFIXES = ("slf4j-", "jcl-over-slf4j", "jul-to-slf4j", "log4j-over-slf4j")


class OwlApiUnavailable(RuntimeError):
    """java, javac or the OWL API jars are missing."""


class OwlApiError(RuntimeError):
    """The checker itself failed (not a finding about an ontology)."""


@dataclass
class FileReport:
    """What the OWL API made of one file."""

    file: str
    unparsed_triples: list[str] = field(default_factory=list)
    dl_violations: list[str] = field(default_factory=list)
    error: str | None = None
    missing_imports: list[str] = field(default_factory=list)
    # Informational: the parser's WARN/ERROR log lines, and entities whose
    # type the parser had to guess because they were not declared.
    warnings: list[str] = field(default_factory=list)
    guessed_declarations: list[str] = field(default_factory=list)
    ontology_iri: str | None = None
    triple_count: int = -1
    saved_to: str | None = None  #: where check_files(save_dir=...) saved the OWL API's RDF/XML

    @property
    def ok(self) -> bool:
        return self.error is None and not self.unparsed_triples and not self.dl_violations and not self.missing_imports

    def summary(self) -> str:
        if self.ok:
            return f"{self.file}: OK ({self.triple_count} triples, ontology {self.ontology_iri})"
        lines = [f"{self.file}: FAILED"]
        if self.error:
            lines.append("  parse error: " + self.error.replace("\n", "\n    "))
        for t in self.unparsed_triples:
            lines.append(f"  unparsed triple: {t}")
        for v in self.dl_violations:
            lines.append(f"  OWL 2 DL violation: {v}")
        for m in self.missing_imports:
            lines.append(f"  missing import: {m}")
        for w in self.warnings:
            lines.append(f"  (parser log: {w})")
        return "\n".join(lines)


# --------------------------------------------------------------------------
# locating java, javac and the jars


def _java_tool(name: str) -> str:
    java_home = os.environ.get("JAVA_HOME")
    if java_home:
        cand = Path(java_home) / "bin" / name
        if cand.is_file() and os.access(cand, os.X_OK):
            return str(cand)
    found = shutil.which(name)
    if not found:
        what = "a JDK (javac)" if name == "javac" else "a Java runtime (java)"
        raise OwlApiUnavailable(f"`{name}` not found on PATH: {what} is needed; {INSTALL_HINT}")
    return found


def _jar_stem(path: Path) -> str:
    return path.name[: -len(".jar")] if path.name.endswith(".jar") else path.name


def _dpkg_jars(package: str) -> list[Path] | None:
    """Top-level /usr/share/java/*.jar files of an installed package, or None
    if dpkg cannot tell."""
    try:
        out = subprocess.run(["dpkg-query", "-L", package], capture_output=True, text=True, check=False)
    except OSError:
        return None
    if out.returncode != 0:
        return None
    jars = []
    for line in out.stdout.splitlines():
        p = Path(line.strip())
        if p.parent == JAVA_DIR and p.suffix == ".jar":
            jars.append(p)
    return jars


def _dpkg_depends(package: str) -> list[str] | None:
    try:
        out = subprocess.run(
            ["dpkg-query", "-W", "-f=${Status}|${Depends}", package],
            capture_output=True,
            text=True,
            check=False,
        )
    except OSError:
        return None
    if out.returncode != 0 or "|" not in out.stdout:
        return None
    status, depends = out.stdout.split("|", 1)
    if "installed" not in status.split():
        return None
    pkgs = []
    for dep in depends.split(","):
        name = dep.split("|")[0].split("(")[0].strip().split(":")[0]
        if name:
            pkgs.append(name)
    return pkgs


def _keep_jar(path: Path) -> bool:
    stem = _jar_stem(path)
    if stem.startswith("owlapi-"):
        return False  # owlapi-distribution.jar already holds every module
    if stem in _SLF4J_KEEP:
        return True
    return not stem.startswith(_SLF4J_DROP_PREFIXES)


def _dedupe(jars: Iterable[Path]) -> list[Path]:
    seen: set[Path] = set()
    result = []
    for j in jars:
        if not j.is_file():
            continue
        real = j.resolve()
        if real in seen:
            continue
        seen.add(real)
        result.append(j)
    return result


def owlapi_classpath() -> str:
    """The classpath for compiling and running OwlCheck (see module doc)."""
    override = os.environ.get("KBS_OWLAPI_CLASSPATH")
    if override:
        return override

    owlapi = JAVA_DIR / "owlapi-distribution.jar"
    if not owlapi.is_file():
        candidates = sorted(JAVA_DIR.glob("owlapi-distribution*.jar"))
        if not candidates:
            raise OwlApiUnavailable(f"the OWL API is not installed ({owlapi} is missing); {INSTALL_HINT}")
        owlapi = candidates[0]

    jars: list[Path] = []
    depends = _dpkg_depends("libowlapi-java")
    if depends is not None:
        for pkg in [*depends, *_EXTRA_PACKAGES]:
            jars.extend(_dpkg_jars(pkg) or [])
    else:
        for pattern in _FALLBACK_JARS:
            matches = sorted(JAVA_DIR.glob(pattern + ".jar"))
            if not matches and "*" not in pattern:
                matches = sorted(JAVA_DIR.glob(pattern + "-[0-9]*.jar"))[:1]
            jars.extend(matches)
    jars = _dedupe(j for j in jars if _keep_jar(j))

    stems = {_jar_stem(j) for j in jars} | {_jar_stem(j.resolve()) for j in jars}
    missing = [
        r
        for r in _REQUIRED_JARS
        if not any(s == r or (s.startswith(r + "-") and s[len(r) + 1 : len(r) + 2].isdigit()) for s in stems)
    ]
    if missing:
        raise OwlApiUnavailable(
            "the OWL API's dependencies are incomplete: no "
            + ", ".join(f"{m}.jar" for m in missing)
            + f" in {JAVA_DIR}; {INSTALL_HINT} (slf4j-jdk14.jar comes with libslf4j-java)"
        )
    return os.pathsep.join(str(p) for p in [owlapi, *jars])


# --------------------------------------------------------------------------
# compiling


def _cache_root() -> Path:
    """$KBS_CACHE_DIR/owlapi, else $XDG_CACHE_HOME/kbs/owlapi, else ~/.cache/kbs/owlapi
    (the same root as kbs.cache_dir())."""
    base = os.environ.get("KBS_CACHE_DIR")
    if base:
        return Path(base) / "owlapi"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "kbs" / "owlapi"


def _compiled_dir(classpath: str) -> Path:
    """Directory holding OwlCheck.class, compiled if not cached yet."""
    if not JAVA_SOURCE.is_file():
        raise OwlApiUnavailable(f"checker source {JAVA_SOURCE} is missing (broken kbs install?)")
    # Keyed by the source's content (and the jars it is compiled against).
    digest = hashlib.sha256(JAVA_SOURCE.read_bytes())
    digest.update(classpath.encode())
    key = digest.hexdigest()[:16]
    target = _cache_root() / key
    if (target / f"{JAVA_MAIN_CLASS}.class").is_file():
        return target

    javac = _java_tool("javac")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=target.parent))
    try:
        proc = subprocess.run(
            [javac, "-nowarn", "-encoding", "UTF-8", "-cp", classpath, "-d", str(tmp), str(JAVA_SOURCE)],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            raise OwlApiError(
                f"javac failed to compile {JAVA_SOURCE} against the OWL API jars "
                f"(classpath {classpath}):\n{proc.stderr}{proc.stdout}"
            )
        tmp.chmod(0o755)
        try:
            os.replace(tmp, target)  # atomic; loses harmlessly to a concurrent compile
        except OSError:
            if not (target / f"{JAVA_MAIN_CLASS}.class").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


# --------------------------------------------------------------------------
# running


def _report_from_json(d: dict) -> FileReport:
    return FileReport(
        file=d["file"],
        unparsed_triples=list(d.get("unparsed_triples") or []),
        dl_violations=list(d.get("dl_violations") or []),
        error=d.get("error"),
        missing_imports=list(d.get("missing_imports") or []),
        warnings=list(d.get("warnings") or []),
        guessed_declarations=list(d.get("guessed_declarations") or []),
        ontology_iri=d.get("ontology_iri"),
        triple_count=int(d.get("triple_count", -1)),
        saved_to=d.get("saved_to"),
    )


def check_files(
    paths: Sequence[str | os.PathLike],
    import_dirs: Sequence[str | os.PathLike] = (),
    timeout: float = 600,
    save_dir: str | os.PathLike | None = None,
) -> list[FileReport]:
    """Load each file with the OWL API; one FileReport per path, in order.

    owl:imports resolve only to local files: those in each file's own
    directory and in ``import_dirs`` (matched by ontology IRI). With
    ``save_dir`` (an existing directory), each file that loads is also saved
    there under its own name as RDF/XML with its prefixes, as Protégé's
    File > Save writes it (``FileReport.saved_to``).

    Raises OwlApiUnavailable if java, javac or the OWL API jars are missing,
    OwlApiError if the checker itself fails.
    """
    paths = [os.fspath(p) for p in paths]
    if not paths:
        return []
    classpath = owlapi_classpath()
    classes = _compiled_dir(classpath)
    java = _java_tool("java")
    cmd = [java, "-Xss8m", "-cp", os.pathsep.join([str(classes), classpath]), JAVA_MAIN_CLASS]
    for d in import_dirs:
        cmd += ["--import-dir", os.fspath(d)]
    if save_dir is not None:
        if not Path(save_dir).is_dir():
            raise OwlApiError(f"save_dir {os.fspath(save_dir)} is not a directory")
        cmd += ["--save-dir", os.fspath(save_dir)]
    cmd += [os.fspath(p) for p in paths]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired as e:
        raise OwlApiError(f"the OWL API checker timed out after {timeout}s on {paths}") from e
    reports = []
    for line in proc.stdout.splitlines():
        line = line.strip()
        if line.startswith("{"):
            reports.append(_report_from_json(json.loads(line)))
    if proc.returncode not in (0, 1) or len(reports) != len(paths):
        raise OwlApiError(
            f"the OWL API checker failed (exit {proc.returncode}, {len(reports)} of "
            f"{len(paths)} reports) running {' '.join(cmd[:4])} ...:\n{proc.stderr.strip()}"
        )
    return reports


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args:
        print("usage: python -m kbs.owlapi_check FILE.owl...", file=sys.stderr)
        return 2
    try:
        reports = check_files(args)
    except (OwlApiUnavailable, OwlApiError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in reports:
        print(r.summary())
    return 0 if all(r.ok for r in reports) else 1


if __name__ == "__main__":
    raise SystemExit(main())
