"""Every option and file bounded (issue 43): numbers that would exhaust memory, file inputs that are not
what they claim, outputs that exist or cannot be written, columns in two roles, and what ``act()`` takes.

The CLI cases run in one subprocess under an address-space limit (RLIMIT_AS), so JAX is imported once: each
case is a command line, and the harness records its exit code, stderr, wall time, the growth of the peak
resident memory, and every change to the work directory (nothing may be written, no input changed)."""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import MAPPING, SMALL_NET, invoke
from test_hostile_files import bounded

import mpen
from mpen.deploy.files import ModelFileError
from mpen.deploy.policy import PolicyFileError, PolicyInputError
from mpen.models.checkpoint import load_model

ADDRESS_SPACE = 3 * 2**30  # RLIMIT_AS of the harness: a refusal that allocated instead would die here
SECONDS = 20  # wall time one refusal may take
GROWTH = 256 * 2**20  # growth of the peak resident memory one refusal may cause
DATA = ("fit", "evaluate", "encode", "plan", "evaluate-policy")


# --------------------------------------------------------------------------------------------------------
# the harness (runs in the subprocess)


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every entry below ``root`` (links not followed): kind, size, mtime and, for small files, a hash (a
    directory by its entries alone: checking that an output is writable makes and removes a file)."""
    out: dict[str, tuple] = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        digest = ""
        if p.is_file() and not p.is_symlink() and st.st_size < 2**24:
            digest = hashlib.sha256(p.read_bytes()).hexdigest()
        when = 0 if p.is_dir() and not p.is_symlink() else st.st_mtime_ns  # entries say what a dir holds
        out[str(p.relative_to(root))] = (st.st_mode, st.st_size if when else 0, when, digest)
    return out


def harness(cases_file: str, results_file: str) -> None:
    """Run every case of ``cases_file`` (id, args, env) through the CLI in this process; write the results."""
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE, ADDRESS_SPACE))
    doc = json.loads(Path(cases_file).read_text())
    root = Path(doc["root"])
    invoke("config")  # imports and the first JAX start-up before any case is measured
    results = {}
    for case in doc["cases"]:
        saved = {k: os.environ.get(k) for k in case["env"]}
        os.environ.update(case["env"])
        before = _snapshot(root)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        signal.alarm(2 * SECONDS)
        start = time.monotonic()
        try:
            res = invoke(*case["args"])
            code, stderr = res.exit_code, res.stderr
        except BaseException as e:
            code, stderr = -1, f"{type(e).__name__}: {e}"
        finally:
            signal.alarm(0)
        seconds = time.monotonic() - start
        growth = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss
        after = _snapshot(root)
        changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
        results[case["id"]] = dict(code=code, stderr=stderr, seconds=seconds, growth=growth, changed=changed)
    Path(results_file).write_text(json.dumps(results))


# --------------------------------------------------------------------------------------------------------
# the cases


def _cases() -> dict[str, tuple[list, dict, str]]:
    """id -> (command line with {placeholders}, environment, the refusal's pattern)."""
    d = ["--data", "{csv}"]
    m = ["--model", "{model}"]
    policy = ["--policy", "{policy}", "--gamma", "0.9"]
    small = {"MPEN_MEMORY_LIMIT_GB": "0.01"}
    slim = ["--data", "{slim}"]  # a log of short lines: its reading fits a limit its windows do not
    tiny = {"MPEN_MEMORY_LIMIT_GB": "0.0003"}
    gib = r"would need about [\d.e+,]+ GiB, more than the limit of [\d.]+ GiB \(MPEN_MEMORY_LIMIT_GB\)"
    cases: dict[str, tuple[list, dict, str]] = {
        # 1. numbers bounded by one memory estimate per command, naming the option to lower
        "memory-simulate-episodes": (
            ["simulate", "--episodes", "2000000000", "--out", "{w}/x.csv"],
            {},
            gib + "; use fewer --episodes",
        ),
        "memory-simulate-distractors": (
            [
                "simulate",
                "--episodes",
                "2",
                "--max-steps",
                "5",
                "--distractors",
                "1000000",
                "--out",
                "{w}/x.csv",
            ],
            {},
            gib + ".*fewer --distractors",
        ),
        "memory-simulate-ib": (
            ["simulate", "--plant", "ib", "--episodes", "100000000", "--out", "{w}/x.csv"],
            {},
            gib,
        ),
        "memory-fit": (
            ["fit", *d, *MAPPING, *SMALL_NET[:6], "--batch-size", "1000000000", "--out", "{w}/m"],
            {},
            gib + "; use a smaller --batch-size",
        ),
        "memory-plan-nfq": (
            ["plan", *d, *m, "--method", "nfq", "--ensemble", "1000000", "--out", "{w}/p"],
            {},
            r"planning by nfq on [\d,]+ rows " + gib + "; use a smaller --ensemble",
        ),
        "memory-plan-table": (
            ["plan", *d, *m, "--bins", "120", "--out", "{w}/p"],
            small,
            r"planning by table .*; use fewer --bins",
        ),
        "memory-plan-rcnn": (
            ["plan", *d, *m, "--method", "rcnn", "--horizon", "1000", "--out", "{w}/p"],
            small,
            r"planning by rcnn .*; use a smaller --horizon",
        ),
        "memory-plan-mpc": (
            [
                "plan",
                *d,
                *m,
                "--method",
                "mpc",
                "--candidates",
                "held",
                "--horizon",
                "5000",
                "--out",
                "{w}/p",
            ],
            {},
            r"--horizon must be at most 1,000",
        ),
        "memory-evaluate": (
            ["evaluate", *slim, *m],
            tiny,
            r"evaluating [\d,]+ rows",
        ),
        "memory-encode": (
            ["encode", *slim, *m, "--out", "{w}/s.csv"],
            tiny,
            r"encoding [\d,]+ rows " + gib,
        ),
        "memory-evaluate-policy-model": (
            [
                "evaluate-policy",
                *d,
                *policy,
                "--method",
                "model",
                "--model-lags",
                "1000000000",
                "--out",
                "{w}/e.json",
            ],
            {},
            gib + "; use a smaller --model-lags",
        ),
        "memory-evaluate-policy-fqe": (
            [
                "evaluate-policy",
                *d,
                *policy,
                "--method",
                "fqe",
                "--bootstrap",
                "2000000000",
                "--out",
                "{w}/e.json",
            ],
            {},
            gib + "; use a smaller --bootstrap",
        ),
        "memory-plan-incumbent": (
            [
                "plan",
                *d,
                *m,
                "--incumbent",
                "{policy}",
                "--eval-method",
                "model",
                "--model-lags",
                "100000000",
                "--out",
                "{w}/p",
            ],
            {},
            gib + "; use a smaller --model-lags",
        ),
        "memory-reproduce-budget": (
            ["reproduce", "--budget", "2000000000", "--out", "{w}/r"],
            {},
            r"one task \(5 trials stepped together, 2,000,000,000 transitions each\) " + gib,
        ),
        "memory-reproduce-grid": (
            [
                "reproduce",
                "--grid",
                "seed=" + ",".join(map(str, range(1000))),
                "--grid",
                "trials=" + ",".join(map(str, range(1, 1001))),
                "--out",
                "{w}/r",
            ],
            {},
            r"the sweep's grid has 1,000,000 points \(1,000 x 1,000\); the limit is 10,000",
        ),
        "memory-reproduce-trials": (
            ["reproduce", "--trials", "1000000", "--out", "{w}/r"],
            {},
            r"--trials must be at most 100,000",
        ),
        "integer-overflow": (
            ["plan", *d, *m, "--method", "nfq", "--steps", "100000000000", "--out", "{w}/p"],
            {},
            r"Invalid value for '--steps': 100,000,000,000 is out of range \(at most 2,147,483,647\)",
        ),
    }
    seeded = {
        "fit": ["fit", *d, *MAPPING, "--out", "{w}/m"],
        "plan": ["plan", *d, *m, "--out", "{w}/p"],
        "evaluate-policy": ["evaluate-policy", *d, *policy, "--out", "{w}/e.json"],
        "simulate": ["simulate", "--out", "{w}/x.csv"],
        "reproduce": ["reproduce", "--out", "{w}/r"],
    }
    for cmd, args in seeded.items():
        cases[f"seed-{cmd}"] = (
            [*args, "--seed", "-1"],
            {},
            r"Invalid value for '--seed': -1 is out of range",
        )
    # 2. every file input checked before it is read, by one helper
    kinds = {
        "fifo": ("{fifo}", r"is a FIFO, not a regular file"),
        "dev-zero": ("{zero}", r"\(a symbolic link to /dev/zero\) is a character device, not a regular file"),
        "sparse-2g": ("{sparse}", r"is binary \(it starts with NUL bytes\), not a CSV text file"),
        "gzip": ("{gz}", r"is gzip-compressed, not a CSV text file; decompress it first"),
        "duplicate-header": ("{dup}", r"column 'x' appears more than once"),
    }
    takes_data = {
        "fit": ["fit", "--data", "{file}", *MAPPING, "--out", "{w}/m"],
        "evaluate": ["evaluate", "--data", "{file}", *m],
        "evaluate-ridge-train": ["evaluate", *d, *m, "--ridge-train", "{file}"],
        "encode": ["encode", "--data", "{file}", *m, "--out", "{w}/s.csv"],
        "plan": ["plan", "--data", "{file}", *m, "--out", "{w}/p"],
        "evaluate-policy": ["evaluate-policy", "--data", "{file}", *policy, "--out", "{w}/e.json"],
    }
    for cmd, args in takes_data.items():
        for kind, (file, match) in kinds.items():
            cases[f"file-{cmd}-{kind}"] = ([a.replace("{file}", file) for a in args], {}, match)
    sweep = ["reproduce", "--out", "{w}/r", "--sweep"]
    cases["file-reproduce-sweep-fifo"] = ([*sweep, "{fifo_toml}"], {}, r"sweep file .* is a FIFO")
    cases["file-reproduce-sweep-large"] = (
        [*sweep, "{large_toml}"],
        {},
        r"has 2,147,483,648 bytes; the limit",
    )
    cases["file-reproduce-sweep-dev-zero"] = ([*sweep, "{zero_toml}"], {}, r"is a character device")
    cases["file-policy-is-a-model"] = (
        ["evaluate-policy", *d, "--policy", "{model}", "--gamma", "0.9", "--out", "{w}/e.json"],
        {},
        r"is a model directory \(written by mpen fit\), not a policy directory",
    )
    cases["file-incumbent-is-a-model"] = (
        ["plan", *d, *m, "--incumbent", "{model}", "--out", "{w}/p"],
        {},
        r"is a model directory \(written by mpen fit\), not a policy directory",
    )
    for cmd in ("evaluate", "encode", "plan"):
        out = {"encode": ["--out", "{w}/s.csv"], "plan": ["--out", "{w}/p"]}.get(cmd, [])
        cases[f"file-{cmd}-model-is-a-policy"] = (
            [cmd, *d, "--model", "{policy}", *out],
            {},
            r"is a policy directory \(written by mpen plan\), not a model directory",
        )
    # 3. no command replaces a file it did not write; an unwritable output is found first
    exists = r"exists; not replacing it \(add --overwrite to replace it\)"
    cases["out-exists-simulate"] = (["simulate", "--out", "{keep}/log.csv"], {}, exists)
    cases["out-exists-encode"] = (["encode", *d, *m, "--out", "{keep}/log.csv"], {}, exists)
    cases["out-exists-evaluate"] = (["evaluate", *d, *m, "--out", "{keep}/e.json"], {}, exists)
    cases["out-exists-evaluate-figure"] = (["evaluate", *d, *m, "--figure", "{keep}/f.png"], {}, exists)
    cases["out-exists-evaluate-policy"] = (
        ["evaluate-policy", *d, *policy, "--out", "{keep}/e.json"],
        {},
        exists,
    )
    cases["out-exists-fit"] = (
        ["fit", *d, *MAPPING, "--out", "{keep}/log.csv"],
        {},
        r"exists and is not a directory; not replacing it",
    )
    cases["out-exists-plan"] = (
        ["plan", *d, *m, "--out", "{keep}/log.csv"],
        {},
        r"exists and is not a directory; not replacing it",
    )
    blocked = {
        "simulate": ["simulate", "--out", "{notdir}/x.csv"],
        "encode": ["encode", *d, *m, "--out", "{notdir}/x.csv"],
        "evaluate": ["evaluate", *d, *m, "--out", "{notdir}/x.json"],
        "evaluate-policy": ["evaluate-policy", *d, *policy, "--out", "{notdir}/x.json"],
        "fit": ["fit", *d, *MAPPING, "--out", "{notdir}/m"],
        "plan": ["plan", *d, *m, "--out", "{notdir}/p"],
        "reproduce": ["reproduce", "--quick", "--out", "{notdir}/r"],
    }
    for cmd, args in blocked.items():
        cases[f"out-unwritable-{cmd}"] = (
            args,
            {},
            r"--out .*notdir/\w+(\.\w+)? cannot be created: .*notdir is not a dir",
        )
    # 4. column roles
    leak = r"column 'reward' is both an observation and the reward column \(a target leak"
    cases["columns-fit-leak"] = (
        ["fit", *d, "--obs", "x,reward", "--action", "action", "--reward", "reward", "--out", "{w}/m"],
        {},
        leak,
    )
    cases["columns-fit-obs-action"] = (
        ["fit", *d, "--obs", "x,action", "--action", "action", "--reward", "reward", "--out", "{w}/m"],
        {},
        r"column 'action' is both an observation and an action",
    )
    cases["columns-fit-time-terminal"] = (
        [
            "fit",
            *d,
            "--obs",
            "x",
            "--action",
            "action",
            "--reward",
            "reward",
            "--time",
            "t",
            "--terminal",
            "t",
            "--out",
            "{w}/m",
        ],
        {},
        r"column 't' is both the time column and the terminal column",
    )
    overrides = {
        "evaluate": ["evaluate", *d, *m],
        "encode": ["encode", *d, *m, "--out", "{w}/s.csv"],
        "plan": ["plan", *d, *m, "--out", "{w}/p"],
        "evaluate-policy": ["evaluate-policy", *d, *policy, "--out", "{w}/e.json"],
    }
    for cmd, args in overrides.items():
        cases[f"columns-{cmd}-leak"] = ([*args, "--obs", "x,x_dot,reward"], {}, leak)
    return cases


CASES = _cases()


@pytest.fixture(scope="module")
def results(fitted, table_policy, tmp_path_factory) -> dict:
    """Every case run once in one subprocess under RLIMIT_AS, in a work directory of hostile inputs."""
    root = tmp_path_factory.mktemp("bounds")
    shutil.copy(fitted["csv"], root / "log.csv")
    shutil.copytree(fitted["model"], root / "model")
    shutil.copytree(table_policy, root / "policy")
    text = (root / "log.csv").read_text()
    for name in ("sparse.csv", "large.toml"):  # 2 GiB of zero bytes, no disk used
        (root / name).touch()
        os.truncate(root / name, 2 * 2**30)
    (root / "gz.csv").write_bytes(gzip.compress(text.encode()))
    (root / "zero.csv").symlink_to("/dev/zero")
    (root / "zero.toml").symlink_to("/dev/zero")
    os.mkfifo(root / "fifo.csv")
    os.mkfifo(root / "fifo.toml")
    header, rest = text.split("\n", 1)
    (root / "dup.csv").write_text(header.replace("theta", "x") + "\n" + rest)
    (root / "keep").mkdir()
    for name in ("log.csv", "e.json", "f.png"):
        (root / "keep" / name).write_text("not mpen's: keep me\n")
    (root / "notdir").write_text("a file where a directory is expected\n")
    (root / "w").mkdir()
    slim = fitted["df"][["episode", "t", "x", "x_dot", "theta", "action", "reward", "terminal"]]
    slim.round(2).to_csv(root / "slim.csv", index=False)
    fill = {
        "slim": "slim.csv",
        "csv": "log.csv",
        "model": "model",
        "policy": "policy",
        "w": "w",
        "sparse": "sparse.csv",
    }
    fill |= {"gz": "gz.csv", "zero": "zero.csv", "fifo": "fifo.csv", "dup": "dup.csv", "keep": "keep"}
    fill |= {
        "notdir": "notdir",
        "fifo_toml": "fifo.toml",
        "large_toml": "large.toml",
        "zero_toml": "zero.toml",
    }
    cases = []
    for cid, (args, env, _) in CASES.items():
        line = [a.format(**{k: str(root / v) for k, v in fill.items()}) for a in args]
        cases.append({"id": cid, "args": line, "env": env})
    (root / "w" / ".keep").write_text("")
    spec = tmp_path_factory.mktemp("bounds-spec")
    (spec / "cases.json").write_text(json.dumps({"root": str(root), "cases": cases}))
    tests = Path(__file__).parent
    code = (
        f"import sys; sys.path.insert(0, {str(tests)!r}); import test_bounds as t; t.harness(*sys.argv[1:])"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(spec / "cases.json"), str(spec / "results.json")],
        capture_output=True,
        text=True,
        timeout=600,
        env=os.environ | {"MPEN_JAX_CACHE": "off"},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads((spec / "results.json").read_text())


@pytest.mark.parametrize("case", list(CASES))
def test_refused_in_one_line_in_bounded_time_and_memory_writing_nothing(results, case):
    r = results[case]
    lines = r["stderr"].strip().splitlines()
    assert r["code"] == 2, r
    errors = [s for s in lines if s.startswith("mpen: error: ")]  # after at most the columns' info line
    assert errors == lines[-1:] and all(s.startswith("mpen: columns") for s in lines[:-1]), r["stderr"]
    assert re.search(CASES[case][2], lines[-1]), lines[-1]
    assert r["changed"] == [], f"written or changed: {r['changed']}"
    assert r["seconds"] < SECONDS, r["seconds"]
    assert r["growth"] < GROWTH, f"peak memory grew by {r['growth']:,} bytes"


def test_every_command_with_a_file_output_or_data_is_covered():
    """The parametrization is over the commands, not one case each."""
    for prefix in ("file-", "out-unwritable-", "columns-", "seed-"):
        commands = (*DATA, "simulate", "reproduce")
        covered = {cmd for cmd in commands if any(c.startswith(prefix + cmd) for c in CASES)}
        wanted = {
            "file-": set(DATA) | {"reproduce"},
            "out-unwritable-": {"simulate", "encode", "evaluate", "fit", "plan", "reproduce"},
            "columns-": set(DATA),
            "seed-": {"fit", "plan", "evaluate", "simulate", "reproduce"},
        }[prefix]
        assert wanted <= covered, (prefix, wanted - covered)


# --------------------------------------------------------------------------------------------------------
# in this process: --overwrite, a damaged run directory, JAX platforms


def test_overwrite_replaces_an_output_file(tmp_path):
    out = tmp_path / "log.csv"
    out.write_text("old")
    res = invoke("simulate", "--episodes", "2", "--max-steps", "5", "--out", out, "--overwrite")
    assert res.exit_code == 0, res.stderr
    assert out.read_text().startswith("episode,t,")


TINY_RUN = ["--conditions", "full", "--trials", "1", "--eval-runs", "2", "--workers", "1"]
TINY_RUN += ["--set", "protocol.random_steps=200", "--set", "protocol.replan_every=200"]
TINY_RUN += ["--set", "protocol.budget=600"]
TINY_RUN += ["--set", "protocol.eval_cap=300"]


@pytest.mark.parametrize(
    "damage",
    [
        lambda d: d | {"trials": 7},
        lambda d: d | {"trials": [{"seed": 0, "curve": "x"}]},
        lambda d: d | {"trials": [d["trials"][0] | {"seed": 5}]},
        lambda d: d | {"trials": [d["trials"][0] | {"curve": [{"transitions": "200"}]}]},
        lambda d: d | {"trials": [d["trials"][0] | {"solved_at": [1]}]},
        lambda d: d | {"seconds": None},
    ],
)
def test_a_damaged_run_being_resumed_is_one_line(tmp_path, damage):
    out = tmp_path / "r"
    first = invoke("reproduce", *TINY_RUN, "--out", out, "--quiet")
    assert first.exit_code == 0, first.stderr
    task = out / "trials" / "full" / "seeds-0-0.json"
    task.write_text(json.dumps(damage(json.loads(task.read_text()))))
    kept = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    res = invoke("reproduce", *TINY_RUN, "--out", out, "--quiet")
    assert res.exit_code == 2, res.stderr
    line = res.stderr.strip()
    assert "\n" not in line and "seeds-0-0.json: this finished task's file is damaged" in line, line
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == kept  # nothing written


def test_a_missing_jax_platform_is_one_line_naming_it(fitted, tmp_path):
    import importlib.util

    if importlib.util.find_spec("jax_cuda12_plugin") or importlib.util.find_spec("jax_cuda13_plugin"):
        pytest.skip("this machine has CUDA")
    out = tmp_path / "p"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "mpen",
            "plan",
            "--data",
            fitted["csv"],
            "--model",
            fitted["model"],
            "--out",
            out,
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=os.environ | {"JAX_PLATFORMS": "cuda"},
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == (
        "mpen: error: JAX_PLATFORMS=cuda asks for cuda, but this machine's JAX has only cpu; unset "
        "JAX_PLATFORMS or name one of those"
    )
    assert not out.exists()


# --------------------------------------------------------------------------------------------------------
# 5. act() takes real numbers only; loading raises the library's own errors

ACT_INPUTS = {
    "int-beyond-float": [10**400, 0, 0],
    "complex": np.array([1 + 1j, 0, 0]),
    "datetime64": np.array(["2020-01-01"] * 3, dtype="datetime64[D]"),
    "masked": np.ma.masked_array([0.0, 0.0, 0.0], mask=[1, 0, 0]),
    "bool": np.array([True, False, True]),
    "strings": ["a", "b", "c"],
    "huge": [1e300, 0.0, 0.0],
    "nan": [np.nan, 0.0, 0.0],
    "shape": np.zeros((3, 1)),
}


@pytest.mark.parametrize("kind", list(ACT_INPUTS))
def test_act_takes_real_numbers_only(table_policy, kind):
    policy = mpen.load_policy(table_policy)
    policy.reset()
    with bounded(), pytest.raises(PolicyInputError) as info:
        policy.act(ACT_INPUTS[kind])
    assert "\n" not in str(info.value)
    policy.reset()
    as_int = policy.act(np.array([0, 0, 0]))
    policy.reset()
    assert as_int == policy.act(np.zeros(3, np.float32))  # int and float arrays are real numbers


def _normalizer_mean(path, config: str) -> None:
    doc = json.loads((path / config).read_text())
    node = doc["obs_normalizer"] if "obs_normalizer" in doc else doc["recall"]["obs_normalizer"]
    node["mean"][0] = 1e308
    (path / config).write_text(json.dumps(doc))


def _unknown_dtype(path) -> None:
    raw = (path / "weights.safetensors").read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    name = next(k for k in header if k != "__metadata__")
    shape = header[name]["shape"]
    size = int(np.prod(shape)) * {"F64": 8, "F32": 4, "I64": 8}[header[name]["dtype"]]
    header[name] = dict(header[name], dtype="F8_E4M3", shape=[size])
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    (path / "weights.safetensors").write_bytes(len(text).to_bytes(8, "little") + text + raw[8 + n :])


@pytest.mark.parametrize("what", ["model", "policy"])
@pytest.mark.parametrize("tamper", ["normalizer-mean-1e308", "unknown-dtype"])
def test_tampered_files_raise_the_librarys_own_errors(fitted, table_policy, tmp_path, what, tamper):
    src, config = (fitted["model"], "config.json") if what == "model" else (table_policy, "policy.json")
    path = tmp_path / what
    shutil.copytree(src, path)
    if tamper == "unknown-dtype":
        _unknown_dtype(path)
    else:
        try:
            _normalizer_mean(path, config)
        except KeyError:
            pytest.skip("this policy keeps its normalization elsewhere")
    load = mpen.load_policy if what == "policy" else load_model
    error = PolicyFileError if what == "policy" else ModelFileError
    match = "normaliz" if tamper.startswith("normalizer") else "corrupt or not safetensors"
    with bounded(), pytest.raises(error, match=match) as info:
        load(path)
    assert "\n" not in str(info.value)
