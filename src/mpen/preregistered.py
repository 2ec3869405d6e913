"""Pre-registered claims: a TOML file lists each number a document states, as the command that measures
it, the checks on its result and the block of seeds it is measured on, before it is run; a claim is run
once, on a block no setting was chosen on, and its result is stored beside the file with the commit that
produced it.

The file (``claims/claims.toml`` in the repository)::

    [spent]                      # development data: no claim may use these seeds
    seeds = [[0, 24], [1000, 1029]]

    [claims.NAME]
    says = "what the documents state, in words"
    command = ["reproduce", "--preset", "efficient"]   # an `mpen reproduce` command without --seed,
    seeds = [21000, 21024]       # --trials and --out: the block (first, last) gives those
    machine = "the machine it is meant for"
    checks = [{condition = "mpen-lqr", metric = "solved_within", within = 10000, at_least = 0.9}]

A check's metric is a field of the run's summary (``summary.json``: ``solved_fraction``,
``median_transitions_to_solve``, ``kept_solved``, ``late_balanced_median``, ...) or ``solved_within``
(the share of trials first solved by ``within`` transitions on the run's axis); it has ``at_least`` or
``at_most``, a number or another condition of the same run (``{condition = "mpen", metric =
"late_balanced_median", at_least = "full"}``: mpen's at least full's). A result holds its claim's
definition and its digest: changing a claim after its run is found by :func:`check_file`, and running it
again is refused (its block is spent).

A claim of a study (a number that no `mpen reproduce` run measures: off-policy estimates, the Industrial
Benchmark) names a script of the repository instead of a command, and the JSON file it writes::

    [claims.NAME]
    says = "..."
    script = ["studies/x/y.py", "--log-seeds", "{first}-{last}", "--json", "{out}/result.json"]
    result = "result.json"       # in {out}, the run directory
    seeds = [7300, 7300]
    machine = "..."
    checks = [{value = "variants.0.mse", at_most = "variants.0.mse_ridge"}]

The runner gives ``{first}``, ``{last}``, ``{trials}`` (the block and its size) and ``{out}`` (the run
directory) and runs the script with this Python from the repository's top. A check's ``value`` is a dotted
path into the result (list items by index): a number, or a list or table of numbers that holds element by
element; its bound a number or another path.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpen.deploy.files import parse_json, read_bounded, read_json
from mpen.deploy.limits import MAX_JSON_BYTES, MAX_SEED, MAX_TRIALS

MAX_CLAIMS_BYTES = 1 * 2**20  # the claims file
MAX_CLAIMS = 1_000  # claims in one file
MAX_CHECKS = 100  # checks of one claim
RESULT_FORMAT = "mpen-claim-result"
OWN_OPTIONS = ("--seed", "--trials", "--out")  # the runner sets them from the claim
METRICS = (
    "solved_fraction",
    "median_transitions_to_solve",
    "final_balanced_mean",
    "final_balanced_median",
    "late_balanced_mean",
    "late_balanced_median",
    "late_runs_at_cap",
    "final_solved_fraction",
    "kept_solved",
    "solved_within",
)


class ClaimsError(ValueError):
    """A claims file, claim or result that cannot be used (one line)."""


def _meets(value: float | None, bound: float | None, at_least: bool) -> bool:
    """Whether ``value`` is at least (or at most) ``bound``; an undefined or non-finite side is not."""
    if value is None or bound is None or not math.isfinite(value) or not math.isfinite(bound):
        return False
    return value >= bound if at_least else value <= bound


@dataclass(frozen=True)
class Check:
    """One condition's metric against a bound (``at_least`` or ``at_most``): a number, or another
    condition's name, whose value of the same metric on the same run is the bound."""

    condition: str
    metric: str
    bound: float | str
    at_least: bool
    within: int | None = None  # solved_within only

    def value(self, summary: list[dict], doc: dict, axis: str) -> float | None:
        """The metric on a run (None: undefined there, e.g. a median transitions to solve of a condition
        that solved fewer than half of its trials)."""
        if self.metric == "solved_within":
            from mpen.experiments.results import solved_at

            trials = doc["conditions"][self.condition]["trials"]
            firsts = [solved_at(t, axis) for t in trials]
            return sum(f is not None and f <= self.within for f in firsts) / len(trials)
        row = next(r for r in summary if r["condition"] == self.condition)
        value = row[self.metric]
        return None if value is None else float(value)

    def bound_value(self, summary: list[dict], doc: dict, axis: str) -> float | None:
        """The bound on a run: the number, or the other condition's value of the metric."""
        if not isinstance(self.bound, str):
            return self.bound
        return Check(self.bound, self.metric, 0.0, self.at_least, self.within).value(summary, doc, axis)

    def holds(self, value: float | None, bound: float | None = None) -> bool:
        """Whether ``value`` meets the bound (``bound``: its value on the run, for a condition's name);
        an undefined value or bound does not."""
        bound = self.bound if bound is None and not isinstance(self.bound, str) else bound
        return _meets(value, bound, self.at_least)

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"condition": self.condition, "metric": self.metric}
        if self.within is not None:
            out["within"] = self.within
        out["at_least" if self.at_least else "at_most"] = self.bound
        return out


@dataclass(frozen=True)
class ResultCheck:
    """A study claim's check: a value of its result JSON (a dotted path) against a bound (a number or
    another path); a list (a table) holds when every element (value) holds against the bound: a number, or
    the bound's list element by element (its table key by key)."""

    value: str
    bound: float | str
    at_least: bool

    def evaluate(self, doc: Any) -> dict:
        got = _at(doc, self.value)
        bound = _at(doc, self.bound) if isinstance(self.bound, str) else self.bound
        entry = {**self.to_dict(), "got": got, "holds": self._holds(got, bound)}
        if isinstance(self.bound, str):
            entry["bound_value"] = bound
        return entry

    def _holds(self, got: Any, bound: Any) -> bool:
        if isinstance(got, dict):  # every value, against the bound or the bound's value of the same key
            bounds = bound if isinstance(bound, dict) else dict.fromkeys(got, bound)
            return bool(got) and set(bounds) == set(got) and all(self._holds(got[k], bounds[k]) for k in got)
        if isinstance(got, list):
            bounds = bound if isinstance(bound, list) else [bound] * len(got)
            return bool(got) and len(bounds) == len(got) and all(map(self._holds, got, bounds))
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (got, bound))
        return numbers and _meets(float(got), float(bound), self.at_least)

    def to_dict(self) -> dict:
        return {"value": self.value, "at_least" if self.at_least else "at_most": self.bound}


def _at(doc: Any, path: str) -> Any:
    """The value at a dotted path of a JSON document (list items by index); ClaimsError if absent."""
    here = doc
    for part in path.split("."):
        if isinstance(here, list) and part.isdigit() and int(part) < len(here):
            here = here[int(part)]
        elif isinstance(here, dict) and part in here:
            here = here[part]
        else:
            raise ClaimsError(f"the result has no {path!r}")
    return here


@dataclass(frozen=True)
class Claim:
    """One pre-registered claim of a claims file: an `mpen reproduce` command, or (``result`` set) a
    study's script and the JSON file it writes in the run directory."""

    name: str
    says: str
    command: tuple[str, ...]  # mpen's arguments, or the script and its arguments
    first_seed: int
    last_seed: int
    machine: str
    checks: tuple[Check, ...] | tuple[ResultCheck, ...]
    definition: dict  # the claim's table as the file has it
    result: str | None = None  # a study claim's result file, in the run directory

    @property
    def is_script(self) -> bool:
        return self.result is not None

    @property
    def trials(self) -> int:
        return self.last_seed - self.first_seed + 1

    @property
    def digest(self) -> str:
        """SHA-256 of the definition (what a stored result must match)."""
        return hashlib.sha256(json.dumps(self.definition, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class ClaimsFile:
    path: Path
    spent: tuple[tuple[int, int], ...]  # seed blocks (first, last) that informed choices
    claims: dict[str, Claim]

    @property
    def results(self) -> Path:
        return self.path.parent / "results"

    def result_path(self, name: str) -> Path:
        return self.results / name / "result.json"

    def run_dir(self, name: str) -> Path:
        return self.results / name / "run"


def _block(value: Any, where: str) -> tuple[int, int]:
    ok = (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    )
    if not ok or not 0 <= value[0] <= value[1] <= MAX_SEED:
        raise ClaimsError(f"{where}: a seed block is [first, last] with 0 <= first <= last <= {MAX_SEED}")
    return value[0], value[1]


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ClaimsError(f"{where}: must be a finite number")
    return float(value)


def _check(raw: Any, where: str) -> Check:
    if not isinstance(raw, dict):
        raise ClaimsError(f"{where}: a check is a table (condition, metric, at_least or at_most)")
    unknown = set(raw) - {"condition", "metric", "at_least", "at_most", "within"}
    if unknown:
        raise ClaimsError(f"{where}: unknown keys {', '.join(sorted(unknown))}")
    condition, metric = raw.get("condition"), raw.get("metric")
    if not isinstance(condition, str) or not condition:
        raise ClaimsError(f"{where}: condition must be a condition's name")
    if metric not in METRICS:
        raise ClaimsError(f"{where}: metric must be one of {', '.join(METRICS)}")
    if ("at_least" in raw) == ("at_most" in raw):
        raise ClaimsError(f"{where}: give exactly one of at_least and at_most")
    key = "at_least" if "at_least" in raw else "at_most"
    bound = raw[key]
    if isinstance(bound, str):
        if not bound or bound == condition:
            raise ClaimsError(f"{where}: {key} names another condition (or is a number)")
    else:
        bound = _number(bound, f"{where}: {key}")
    within = raw.get("within")
    if (metric == "solved_within") != (within is not None):
        raise ClaimsError(f"{where}: within (transitions) goes with the metric solved_within, and only there")
    if within is not None and (isinstance(within, bool) or not isinstance(within, int) or within < 0):
        raise ClaimsError(f"{where}: within must be a non-negative integer")
    return Check(condition, metric, bound, key == "at_least", within)


def _result_check(raw: Any, where: str) -> ResultCheck:
    if not isinstance(raw, dict) or set(raw) - {"value", "at_least", "at_most"}:
        raise ClaimsError(f"{where}: a study's check is a table of value and at_least or at_most")
    if not isinstance(raw.get("value"), str) or not raw["value"]:
        raise ClaimsError(f"{where}: value is a dotted path into the result")
    if ("at_least" in raw) == ("at_most" in raw):
        raise ClaimsError(f"{where}: give exactly one of at_least and at_most")
    key = "at_least" if "at_least" in raw else "at_most"
    bound = raw[key]
    if not isinstance(bound, str) or not bound:
        bound = _number(bound, f"{where}: {key}")
    return ResultCheck(raw["value"], bound, key == "at_least")


def _relative(path: Any, where: str) -> str:
    """A path inside the repository (or the run directory): relative, without '..'."""
    if not isinstance(path, str) or not path or path.startswith("/") or ".." in path.split("/"):
        raise ClaimsError(f"{where}: a relative path without '..'")
    return path


def _script_claim(name: str, raw: dict, where: str) -> Claim:
    script, result = raw["script"], _relative(raw["result"], f"{where}: result")
    if not isinstance(script, list) or not script or not all(isinstance(c, str) for c in script):
        raise ClaimsError(f"{where}: script is a list of strings, a Python file and its arguments")
    if not _relative(script[0], f"{where}: script").endswith(".py"):
        raise ClaimsError(f"{where}: script's first word is a Python file of the repository")
    if not any("{out}" in a for a in script[1:]):
        raise ClaimsError(f"{where}: script must write into the run directory, {{out}}")
    first, last = _block(raw["seeds"], f"{where}: seeds")
    checks = raw["checks"]
    if not isinstance(checks, list) or not 1 <= len(checks) <= MAX_CHECKS:
        raise ClaimsError(f"{where}: checks is a list of 1 to {MAX_CHECKS} checks")
    parsed = tuple(_result_check(c, f"{where}: check {i + 1}") for i, c in enumerate(checks))
    return Claim(name, raw["says"], tuple(script), first, last, raw["machine"], parsed, raw, result)


def _claim(name: str, raw: Any, where: str) -> Claim:
    if not isinstance(raw, dict):
        raise ClaimsError(f"{where}: a claim is a table")
    script = "script" in raw
    need = {"says", "seeds", "machine", "checks"} | ({"script", "result"} if script else {"command"})
    if set(raw) != need:
        missing, unknown = need - set(raw), set(raw) - need
        what = [f"missing {', '.join(sorted(missing))}"] * bool(missing)
        what += [f"unknown {', '.join(sorted(unknown))}"] * bool(unknown)
        raise ClaimsError(f"{where}: {'; '.join(what)}")
    if not isinstance(raw["says"], str) or not isinstance(raw["machine"], str):
        raise ClaimsError(f"{where}: says and machine are strings")
    if script:
        return _script_claim(name, raw, where)
    command = raw["command"]
    if not isinstance(command, list) or not command or not all(isinstance(c, str) for c in command):
        raise ClaimsError(f"{where}: command is a list of strings, the arguments of `mpen`")
    if command[0] != "reproduce":
        raise ClaimsError(f"{where}: command must be an `mpen reproduce` command (its first word reproduce)")
    own = [c for c in command if c.split("=")[0] in OWN_OPTIONS]
    if own:
        raise ClaimsError(f"{where}: command may not set {', '.join(own)}: the seed block sets them")
    first, last = _block(raw["seeds"], f"{where}: seeds")
    if last - first + 1 > MAX_TRIALS:
        raise ClaimsError(f"{where}: at most {MAX_TRIALS:,} trials")
    checks = raw["checks"]
    if not isinstance(checks, list) or not 1 <= len(checks) <= MAX_CHECKS:
        raise ClaimsError(f"{where}: checks is a list of 1 to {MAX_CHECKS} checks")
    parsed = tuple(_check(c, f"{where}: check {i + 1}") for i, c in enumerate(checks))
    return Claim(name, raw["says"], tuple(command), first, last, raw["machine"], parsed, raw)


def _overlap(a: tuple[int, int], b: tuple[int, int]) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


def load_claims(path: Path) -> ClaimsFile:
    """Read and check a claims file: its size, every claim, and that no claim's seeds overlap a spent
    block or another claim's (ClaimsError, one line)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_CLAIMS_BYTES:
            raise ClaimsError(f"{path}: larger than {MAX_CLAIMS_BYTES:,} bytes")
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ClaimsError(f"cannot read the claims file {path}: {e.strerror or e}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ClaimsError(f"{path} is not valid TOML: {e}") from None
    unknown = set(doc) - {"spent", "claims"}
    if unknown:
        raise ClaimsError(f"{path}: unknown tables {', '.join(sorted(unknown))} (spent, claims)")
    spent_doc = doc.get("spent", {})
    if (
        not isinstance(spent_doc, dict)
        or set(spent_doc) - {"seeds"}
        or not isinstance(spent_doc.get("seeds", []), list)
    ):
        raise ClaimsError(f"{path}: [spent] holds seeds = [[first, last], ...]")
    spent = tuple(_block(b, f"{path}: spent seeds") for b in spent_doc.get("seeds", []))
    raw_claims = doc.get("claims", {})
    if not isinstance(raw_claims, dict) or len(raw_claims) > MAX_CLAIMS:
        raise ClaimsError(f"{path}: [claims] holds at most {MAX_CLAIMS} claims")
    claims = {n: _claim(n, c, f"{path}: claim {n}") for n, c in raw_claims.items()}
    for c in claims.values():
        if not c.name.replace("-", "").replace("_", "").isalnum():
            raise ClaimsError(f"{path}: claim name {c.name!r}: letters, digits, - and _ only")
        block = (c.first_seed, c.last_seed)
        hit = next((s for s in spent if _overlap(block, s)), None)
        if hit:
            raise ClaimsError(f"{path}: claim {c.name}'s seeds overlap the spent block {hit[0]}-{hit[1]}")
        other = next(
            (o for o in claims.values() if o.name < c.name and _overlap(block, (o.first_seed, o.last_seed))),
            None,
        )
        if other:
            raise ClaimsError(f"{path}: claims {other.name} and {c.name} share seeds; a block is used once")
    return ClaimsFile(path, spent, claims)


def _git(args: list[str], cwd: Path) -> str:
    done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        why = done.stderr.strip().splitlines()[0] if done.stderr.strip() else f"exit {done.returncode}"
        raise ClaimsError(f"git {' '.join(args)} failed in {cwd}: {why}")
    return done.stdout


def committed_tree(where: Path, results: Path) -> str:
    """The commit of the clean checkout holding ``where`` (ClaimsError if a tracked file has changes; the
    results folder may change, it is where results go)."""
    top = Path(_git(["rev-parse", "--show-toplevel"], where).strip())
    spec = ["."]
    if Path(results).resolve().is_relative_to(top.resolve()):
        spec.append(f":(exclude){Path(results).resolve().relative_to(top.resolve()).as_posix()}")
    changed = _git(["status", "--porcelain", "--untracked-files=no", "--", *spec], top).strip()
    if changed:
        first = changed.splitlines()[0]
        raise ClaimsError(
            f"the checkout has uncommitted changes ({first.strip()}, ...): a claim runs on a commit"
        )
    return _git(["rev-parse", "HEAD"], top).strip()


def evaluate(claim: Claim, run_dir: Path) -> list[dict]:
    """Every check of ``claim`` on the finished run in ``run_dir``: its value and whether it holds."""
    if claim.is_script:
        result = read_json(run_dir / str(claim.result), "the study's result", ClaimsError, MAX_JSON_BYTES)
        return [c.evaluate(result) for c in claim.checks]  # type: ignore[union-attr]
    doc = read_json(run_dir / "results.json", "the run's results", ClaimsError, MAX_JSON_BYTES)
    data = read_bounded(run_dir / "summary.json", "the run's summary", ClaimsError, MAX_JSON_BYTES)
    summary = parse_json(data, f"the run's summary {run_dir / 'summary.json'}", ClaimsError)
    if not isinstance(summary, list) or not all(isinstance(row, dict) for row in summary):
        raise ClaimsError(f"{run_dir / 'summary.json'} does not hold a list of condition rows")
    axis = summary[0]["axis"] if summary else "transitions"
    out = []
    for c in claim.checks:
        for name in (c.condition, c.bound):
            if isinstance(name, str) and name not in doc["conditions"]:
                raise ClaimsError(f"claim {claim.name}: the run has no condition {name}")
        value, bound = c.value(summary, doc, axis), c.bound_value(summary, doc, axis)
        entry = {**c.to_dict(), "value": value, "holds": c.holds(value, bound)}
        if isinstance(c.bound, str):
            entry["bound_value"] = bound
        out.append(entry)
    return out


def subprocess_mpen(args: Sequence[str]) -> int:
    """Run ``mpen ARGS`` in a fresh process of this Python (its progress goes to this process's stderr)."""
    return subprocess.run([sys.executable, "-m", "mpen", *args]).returncode


def subprocess_python(args: Sequence[str], cwd: Path) -> int:
    """Run ``python ARGS`` (a study's script) with this Python in ``cwd``."""
    return subprocess.run([sys.executable, *args], cwd=cwd).returncode


def _script_args(claims: ClaimsFile, claim: Claim, run_dir: Path) -> tuple[Path, list[str]]:
    """The repository's top and the script's arguments with the block and the run directory filled in;
    the script must be a committed file of the repository."""
    top = Path(_git(["rev-parse", "--show-toplevel"], claims.path.parent).strip())
    try:
        _git(["ls-files", "--error-unmatch", claim.command[0]], top)
    except ClaimsError:
        raise ClaimsError(
            f"claim {claim.name}: {claim.command[0]} is not a committed file of {top}"
        ) from None
    fill = {"{first}": str(claim.first_seed), "{last}": str(claim.last_seed), "{trials}": str(claim.trials)}
    fill["{out}"] = str(run_dir.resolve())
    args = []
    for a in claim.command:
        for key, value in fill.items():
            a = a.replace(key, value)
        args.append(a)
    return top, args


def run_claim(
    claims: ClaimsFile,
    name: str,
    extra: Sequence[str] = (),
    mpen: Callable[[Sequence[str]], int] = subprocess_mpen,
    provenance: Callable[[], dict] | None = None,
    python: Callable[[Sequence[str], Path], int] = subprocess_python,
) -> dict:
    """Run claim ``name`` once at the checkout's commit and store its result (the returned document) in
    ``results/NAME/result.json`` beside the claims file; a run interrupted before its result resumes from
    ``results/NAME/run``. ``extra``: options that change where it runs, not what (``--workers``)."""
    if name not in claims.claims:
        raise ClaimsError(
            f"no claim {name!r} in {claims.path} (claims: {', '.join(claims.claims) or 'none'})"
        )
    claim = claims.claims[name]
    result = claims.result_path(name)
    if result.exists():
        raise ClaimsError(
            f"claim {name} was run already ({result}); a block is used once: register a new claim"
        )
    commit = committed_tree(claims.path.parent, claims.results)
    try:
        _git(["ls-files", "--error-unmatch", claims.path.name], claims.path.parent)
    except ClaimsError:
        why = f"{claims.path} is not committed: a claim runs as the commit registered it"
        raise ClaimsError(why) from None
    run_dir = claims.run_dir(name)
    started = time.time()
    if claim.is_script:
        if extra:
            raise ClaimsError(f"claim {name} runs a study's script, which takes no {' '.join(extra[:1])}")
        top, args = _script_args(claims, claim, run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        code, ran = python(args, top), ["python", *args]
    else:
        args = [*claim.command, "--seed", str(claim.first_seed), "--trials", str(claim.trials)]
        args += ["--out", str(run_dir), *extra]
        code, ran = mpen(args), ["mpen", *args]
    if code != 0:
        raise ClaimsError(f"claim {name}: {' '.join(ran[:2])} exited {code}; no result stored")
    if committed_tree(claims.path.parent, claims.results) != commit:
        raise ClaimsError(
            f"claim {name}: the checkout moved off {commit[:12]} during the run; no result stored"
        )
    checks = evaluate(claim, run_dir)
    doc = {
        "format": RESULT_FORMAT,
        "claim": name,
        "says": claim.says,
        "holds": all(c["holds"] for c in checks),
        "checks": checks,
        "commit": commit,
        "seeds": [claim.first_seed, claim.last_seed],
        "command": ran,
        "wall_seconds": round(time.time() - started, 1),
        "definition": claim.definition,
        "definition_sha256": claim.digest,
    }
    if provenance is not None:
        doc["provenance"] = provenance()
    from mpen.deploy.files import write_atomically

    write_atomically(result, json.dumps(doc, indent=1))
    return doc


def check_file(claims: ClaimsFile) -> list[str]:
    """What is wrong with the stored results (empty: nothing): a result whose claim is gone or changed
    since its run, or whose checks no longer follow from its run's files."""
    problems = []
    if claims.results.is_dir():
        for entry in sorted(claims.results.iterdir()):
            result = entry / "result.json"
            if not os.path.lexists(result):
                continue
            try:
                doc = read_json(result, "the claim result", ClaimsError, MAX_CLAIMS_BYTES)
            except ClaimsError as e:
                problems.append(str(e))
                continue
            claim = claims.claims.get(entry.name)
            if not isinstance(doc, dict) or doc.get("format") != RESULT_FORMAT:
                problems.append(f"{result}: not a claim result")
            elif claim is None:
                problems.append(f"{result}: its claim {entry.name} is no longer in {claims.path}")
            elif doc.get("definition_sha256") != claim.digest:
                problems.append(
                    f"claim {entry.name} was changed after its run (its result is of another definition)"
                )
            else:
                try:
                    again = evaluate(claim, claims.run_dir(entry.name))
                except (OSError, ValueError, KeyError, ClaimsError) as e:
                    problems.append(f"claim {entry.name}: its run cannot be read ({e})")
                    continue
                if again != doc.get("checks"):
                    problems.append(
                        f"claim {entry.name}: its stored checks do not follow from its run's files"
                    )
    return problems


def status(claims: ClaimsFile, name: str) -> str:
    """registered (not run), running (a run directory, no result yet), holds or fails."""
    result = claims.result_path(name)
    if os.path.lexists(result):  # a file, or something in its place that read_json refuses unopened
        try:
            doc = read_json(result, "the claim result", ClaimsError, MAX_CLAIMS_BYTES)
        except ClaimsError:
            return "unreadable"
        return "holds" if doc.get("holds") else "fails"
    return "running" if claims.run_dir(name).exists() else "registered"
