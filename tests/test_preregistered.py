"""Pre-registered claims (mpen.preregistered, `mpen claims`): the file's checks (a seed block spent or used
twice, the runner's own options, malformed checks), a claim run once at a clean commit with its result
checked against the run's own summary, and a changed claim or a dirty checkout found."""

from __future__ import annotations

import json
import subprocess

import pytest
from conftest import invoke

from mpen.preregistered import ClaimsError, check_file, evaluate, load_claims, run_claim

TINY = [
    "reproduce", "--conditions", "full", "--eval-runs", "2", "--set", "protocol.random_steps=300",
    "--set", "protocol.budget=600", "--set", "protocol.replan_every=300",
    "--set", "protocol.eval_cap=200",
]  # fmt: skip


def claims_toml(seeds=(50000, 50001), command=TINY, checks=None, spent="[[0, 24], [1000, 1029]]", extra=""):
    checks = checks or [
        '{condition = "full", metric = "final_balanced_mean", at_least = 1}',
        '{condition = "full", metric = "solved_within", within = 600, at_most = 1}',
    ]
    return (
        f"[spent]\nseeds = {spent}\n\n[claims.tiny]\nsays = 'full balances'\n"
        f"command = {json.dumps(list(command))}\nseeds = {list(seeds)}\nmachine = 'any'\n"
        f"checks = [{', '.join(checks)}]\n{extra}"
    )


def write(tmp_path, text):
    path = tmp_path / "claims" / "claims.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return path


OTHER = "\n[claims.other]\nsays = 'x'\ncommand = ['reproduce']\nseeds = [50001, 50003]\nmachine = 'any'\n"
OTHER += "checks = [{condition = 'full', metric = 'kept_solved', at_least = 0.9}]\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (claims_toml(seeds=(1020, 1040)), "overlap the spent block 1000-1029"),
        (claims_toml(extra=OTHER), "share seeds"),
        (claims_toml(command=[*TINY, "--seed", "3"]), "may not set --seed"),
        (claims_toml(command=[*TINY, "--out=x"]), "may not set --out"),
        (claims_toml(command=["fit", "--data", "x"]), "mpen reproduce"),
        (
            claims_toml(checks=['{condition = "full", metric = "luck", at_least = 1}']),
            "metric must be one of",
        ),
        (
            claims_toml(checks=['{condition = "full", metric = "kept_solved", at_least = 1, at_most = 2}']),
            "exactly one",
        ),
        (claims_toml(checks=['{condition = "full", metric = "solved_within", at_least = 1}']), "within"),
        (
            claims_toml(checks=['{condition = "full", metric = "kept_solved", at_least = "full"}']),
            "names another condition",
        ),
        (claims_toml(seeds=(5, 2)), "seed block"),
        (claims_toml(spent="[[3]]"), "seed block"),
        ("[claims.a]\nsays = 1", "missing"),
        ("[claims", "not valid TOML"),
    ],
)
def test_a_bad_claims_file_is_one_line_and_exit_2(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ClaimsError, match=message):
        load_claims(path)
    res = invoke("claims", "list", "--file", path)
    assert (
        res.exit_code == 2 and message.split()[0] in res.stderr and len(res.stderr.strip().splitlines()) == 1
    )


def test_an_oversized_claims_file_is_refused_before_it_is_read(tmp_path):
    path = write(tmp_path, "#" * (2**20 + 1))
    with pytest.raises(ClaimsError, match="larger than"):
        load_claims(path)


def git(repo, *args):
    base = ["git", "-c", "user.email=t@t", "-c", "user.name=t", "-c", "commit.gpgsign=false"]
    subprocess.run([*base, *args], cwd=repo, check=True, capture_output=True)


@pytest.fixture
def repo(tmp_path):
    path = write(tmp_path, claims_toml())
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", "claims/claims.toml")
    git(tmp_path, "commit", "-q", "-m", "register")
    return path


def test_a_claim_runs_once_at_a_commit_and_its_result_follows_from_its_run(repo):
    """`mpen claims run` (the real path: mpen reproduce in a fresh process) stores the result with the
    commit and the definition's digest; its values are those of the run's own summary; a second run is
    refused, and `check` finds nothing wrong until the claim is changed."""
    res = invoke("claims", "run", "tiny", "--file", repo, "--workers", "1")
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    assert "claim tiny holds" in res.stdout
    claims = load_claims(repo)
    doc = json.loads(claims.result_path("tiny").read_text())
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo.parent, capture_output=True, text=True)
    assert doc["commit"] == head.stdout.strip() and doc["seeds"] == [50000, 50001]
    assert doc["definition_sha256"] == claims.claims["tiny"].digest and doc["holds"]
    run = json.loads((claims.run_dir("tiny") / "results.json").read_text())
    assert [t["seed"] for t in run["conditions"]["full"]["trials"]] == [50000, 50001]
    summary = json.loads((claims.run_dir("tiny") / "summary.json").read_text())
    assert doc["checks"][0]["value"] == summary[0]["final_balanced_mean"]
    solved = [t["solved_at"] for t in run["conditions"]["full"]["trials"]]
    assert doc["checks"][1]["value"] == sum(s is not None for s in solved) / 2  # the axis ends at 600
    assert check_file(claims) == [] and invoke("claims", "check", "--file", repo).exit_code == 0
    assert "holds" in invoke("claims", "list", "--file", repo).stdout

    again = invoke("claims", "run", "tiny", "--file", repo)
    assert again.exit_code == 2 and "run already" in again.stderr

    repo.write_text(repo.read_text().replace("at_least = 1}", "at_least = 2}"))
    git(repo.parent, "commit", "-q", "-am", "move the bar")
    assert any("changed after its run" in p for p in check_file(load_claims(repo)))
    assert invoke("claims", "check", "--file", repo).exit_code == 1


def test_a_claim_is_not_run_on_uncommitted_changes(repo):
    (repo.parent / "notes.txt").write_text("untracked files do not count")
    repo.write_text(repo.read_text() + "\n# an uncommitted edit\n")
    calls = []
    with pytest.raises(ClaimsError, match="uncommitted changes"):
        run_claim(load_claims(repo), "tiny", mpen=lambda args: calls.append(args) or 0)
    assert calls == [] and not (repo.parent / "results").exists()


def test_a_claim_is_not_run_from_an_uncommitted_claims_file(tmp_path):
    path = write(tmp_path, claims_toml())
    (tmp_path / "README").write_text("a commit without the claims file")
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", "README")
    git(tmp_path, "commit", "-q", "-m", "first")
    with pytest.raises(ClaimsError, match="not committed"):
        run_claim(load_claims(path), "tiny", mpen=lambda args: 0)


def test_an_unknown_claim_and_a_failed_run_store_nothing(repo):
    claims = load_claims(repo)
    with pytest.raises(ClaimsError, match="no claim 'nope'"):
        run_claim(claims, "nope")
    with pytest.raises(ClaimsError, match="exited 3"):
        run_claim(claims, "tiny", mpen=lambda args: 3)
    assert not claims.result_path("tiny").exists()


def test_the_repositorys_claims_file_is_valid_and_its_results_match():
    from pathlib import Path

    claims = load_claims(Path(__file__).resolve().parents[1] / "claims" / "claims.toml")
    assert claims.claims and check_file(claims) == []


def test_stored_results_are_read_with_bounds(tmp_path):
    """A result file that is a FIFO, oversized or not JSON is reported in one line by `check` and `list`
    (never opened for reading, never read without end), and a run's summary is read the same way."""
    import os

    from mpen.preregistered import MAX_CLAIMS_BYTES, evaluate, status

    claims = load_claims(write(tmp_path, claims_toml()))
    folder = claims.result_path("tiny").parent
    folder.mkdir(parents=True)
    os.mkfifo(claims.result_path("tiny"))
    assert status(claims, "tiny") == "unreadable"
    os.remove(claims.result_path("tiny"))
    claims.result_path("tiny").write_bytes(b" " * (MAX_CLAIMS_BYTES + 1))
    assert status(claims, "tiny") == "unreadable"
    (problem,) = check_file(claims)
    assert "the limit is" in problem and "\n" not in problem
    claims.result_path("tiny").write_text("[1, 2")
    assert "not valid JSON" in check_file(claims)[0]
    run = claims.run_dir("tiny")
    run.mkdir(parents=True)
    (run / "results.json").write_text('{"conditions": {}}')
    os.mkfifo(run / "summary.json")
    with pytest.raises(ClaimsError, match="summary"):
        evaluate(claims.claims["tiny"], run)


def test_a_check_against_another_condition_reads_its_value_on_the_same_run(tmp_path):
    """at_least / at_most naming a condition: the bound is that condition's value of the same metric on the
    run (recorded as bound_value); an undefined side fails; a condition the run lacks is refused."""
    checks = [
        '{condition = "mpen", metric = "late_balanced_median", at_least = "full"}',
        '{condition = "full", metric = "late_balanced_median", at_least = "mpen"}',
        '{condition = "mpen", metric = "median_transitions_to_solve", at_most = "full"}',
        '{condition = "mpen", metric = "late_balanced_median", at_most = 1e9}',
    ]
    claims = load_claims(write(tmp_path, claims_toml(checks=checks)))
    run = tmp_path / "run"
    run.mkdir()
    late, solve = "late_balanced_median", "median_transitions_to_solve"
    rows = [
        {"condition": "mpen", "axis": "transitions", late: 900.0, solve: 5.0},
        {"condition": "full", "axis": "transitions", late: 400.0, solve: None},
    ]
    (run / "summary.json").write_text(json.dumps(rows))
    (run / "results.json").write_text(json.dumps({"conditions": {"mpen": {}, "full": {}}}))
    got = evaluate(claims.claims["tiny"], run)
    assert [(c["value"], c.get("bound_value"), c["holds"]) for c in got] == [
        (900.0, 400.0, True), (400.0, 900.0, False), (5.0, None, False), (900.0, None, True),
    ]  # fmt: skip
    assert got[0]["at_least"] == "full" and "bound_value" not in got[3]
    (run / "results.json").write_text(json.dumps({"conditions": {"mpen": {}}}))
    with pytest.raises(ClaimsError, match="no condition full"):
        evaluate(claims.claims["tiny"], run)


SCRIPT = """import json, sys
out, first, last, trials = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
json.dump({"mse": [1.0, 2.0, 3.0], "ridge": [2.0, 2.0, 4.0], "logs": list(range(first, last + 1)),
           "coverage": {"all": 0.9}, "r2": {"osc": 0.01, "ar": -0.02}, "trials": trials},
          open(out + "/result.json", "w"))
"""


def script_toml(
    script=("studies/tiny.py", "{out}", "{first}", "{last}", "{trials}"), checks=None, result="result.json"
):
    checks = checks or [
        '{value = "mse", at_most = "ridge"}',
        '{value = "coverage.all", at_least = 0.8}',
        '{value = "logs.1", at_least = 7301}',
        '{value = "r2", at_most = 0.02}',
        '{value = "trials", at_least = 2}',
    ]
    return (
        "[spent]\nseeds = [[0, 24]]\n\n[claims.study]\nsays = 'the study holds'\n"
        f"script = {json.dumps(list(script))}\nresult = {json.dumps(result)}\nseeds = [7300, 7301]\n"
        f"machine = 'any'\nchecks = [{', '.join(checks)}]\n"
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (script_toml(script=("../x.py", "{out}")), "without '..'"),
        (script_toml(script=("studies/tiny.sh", "{out}")), "a Python file"),
        (script_toml(script=("studies/tiny.py", "/tmp/x")), "into the run directory"),
        (script_toml(result="/tmp/result.json"), "result: a relative path"),
        (script_toml(checks=['{value = "mse"}']), "exactly one of at_least and at_most"),
        (script_toml(checks=['{value = "mse", at_most = true}']), "finite number"),
        (script_toml(checks=['{metric = "mse", at_most = 1}']), "a study's check is a table"),
        (script_toml() + "command = ['reproduce']\n", "unknown command"),
    ],
)
def test_a_bad_study_claim_is_one_line(tmp_path, text, message):
    with pytest.raises(ClaimsError, match=message):
        load_claims(write(tmp_path, text))


@pytest.fixture
def study_repo(tmp_path):
    path = write(tmp_path, script_toml())
    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / "tiny.py").write_text(SCRIPT)
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", "claims/claims.toml", "studies/tiny.py")
    git(tmp_path, "commit", "-q", "-m", "register")
    return path


def test_a_study_claim_runs_its_script_once_and_checks_its_result(study_repo):
    """A study's claim runs its committed script with the block and the run directory filled in; a list
    value holds element by element against another path; `check` finds a result file edited after."""
    res = invoke("claims", "run", "study", "--file", study_repo)
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    shown = "mse: [1.0, 2.0, 3.0] <= ridge ([2.0, 2.0, 4.0]): holds"
    assert "claim study holds" in res.stdout and shown in res.stdout
    claims = load_claims(study_repo)
    doc = json.loads(claims.result_path("study").read_text())
    assert doc["holds"] and doc["command"][:2] == ["python", "studies/tiny.py"]
    got = [c["got"] for c in doc["checks"]]
    assert got == [[1.0, 2.0, 3.0], 0.9, 7301, {"osc": 0.01, "ar": -0.02}, 2]
    assert check_file(claims) == []
    assert invoke("claims", "run", "study", "--file", study_repo).exit_code == 2  # the block is spent
    result = claims.run_dir("study") / "result.json"
    result.write_text(result.read_text().replace("3.0]", "5.0]"))
    assert any("do not follow" in p for p in check_file(claims))
    (check,) = evaluate(one_check(study_repo.parents[1], "mse", "at_most", "ridge"), claims.run_dir("study"))
    assert check["holds"] is False  # 5 > 4 at the last element
    (table,) = evaluate(one_check(study_repo.parents[1], "r2", "at_most", 0.0), claims.run_dir("study"))
    assert table["holds"] is False  # osc's 0.01 > 0


def test_a_study_claim_needs_a_committed_script_and_takes_no_workers(tmp_path):
    path = write(tmp_path, script_toml())
    (tmp_path / "studies").mkdir()
    (tmp_path / "studies" / "tiny.py").write_text(SCRIPT)
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", "claims/claims.toml")
    git(tmp_path, "commit", "-q", "-m", "register without the script")
    calls = []
    with pytest.raises(ClaimsError, match="not a committed file"):
        run_claim(load_claims(path), "study", python=lambda args, cwd: calls.append(args) or 0)
    with pytest.raises(ClaimsError, match="takes no --workers"):
        run_claim(load_claims(path), "study", ["--workers", "2"], python=lambda args, cwd: 0)
    assert calls == [] and not load_claims(path).result_path("study").exists()
    run = tmp_path / "fake-run"
    run.mkdir()
    (run / "result.json").write_text('{"mse": [1]}')
    with pytest.raises(ClaimsError, match="has no 'nope'"):
        evaluate(one_check(tmp_path, "nope", "at_least", 1), run)


def one_check(base, value, side, bound):
    """A study claim of one check, read from a claims file of its own under ``base``."""
    folder = base / "one-check"
    folder.mkdir(exist_ok=True)
    check = f"{{value = {json.dumps(value)}, {side} = {json.dumps(bound)}}}"
    return load_claims(write(folder, script_toml(checks=[check]))).claims["study"]
