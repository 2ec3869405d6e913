"""Provenance (mpen.provenance) in run.json, model and policy directories: what it records, that nothing reads
it back (old files without it load, resuming ignores it), and the git state against a scratch repository."""

from __future__ import annotations

import json
import shutil
import subprocess
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest
from typer.testing import CliRunner

from mpen import __version__
from mpen.cli import app
from mpen.data.windows import Normalizer
from mpen.deploy.controllers import TableController
from mpen.deploy.policy import Policy, RecallNet, load_policy, save_policy
from mpen.models.checkpoint import CONFIG, MPENModel, load_model, save_model
from mpen.models.mpen import MPENConfig, init_params
from mpen.provenance import PACKAGES, command_line, cpu_model, git_state, provenance

ROOT = Path(__file__).resolve().parents[1]
HAS_GIT = shutil.which("git") is not None


def test_the_record():
    p = provenance()
    assert p["mpen"] == __version__
    assert set(p["packages"]) == set(PACKAGES) and p["packages"]["numpy"] == np.__version__
    assert p["jax"]["backend"] == jax.default_backend() and p["jax"]["device_count"] == len(jax.devices())
    assert "jax" not in provenance(jax=False)
    json.dumps(p)  # plain JSON


def test_the_cpu_model(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nvendor_id\t: X\nmodel name\t: Some CPU @ 2.0GHz\n\nmodel name\t: other\n"
    )
    assert cpu_model(info) == "Some CPU @ 2.0GHz"
    assert provenance(jax=False)["cpu"] == cpu_model()


def test_version_is_the_packages():
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"] == __version__


def test_packages_cover_the_declared_dependencies():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {d.split(">")[0].split("<")[0].split("=")[0].split("[")[0].strip() for d in deps}
    assert names <= set(PACKAGES), names - set(PACKAGES)


def test_command_line(tmp_path, monkeypatch):
    assert command_line(["/x/.venv/bin/mpen", "reproduce", "--out", "a b"]) == "mpen reproduce --out 'a b'"
    assert command_line(["/x/src/mpen/cli/__main__.py", "plan"]) == "mpen plan"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "studies" / "tools").mkdir(parents=True)
    script = tmp_path / "studies" / "tools" / "study.py"
    assert command_line([str(script), "--trials", "3"]) == "python studies/tools/study.py --trials 3"


@pytest.mark.skipif(not HAS_GIT, reason="needs git")
def test_git_state_of_a_checkout(tmp_path):
    def git(*args):
        return subprocess.run(["git", *args], cwd=tmp_path, capture_output=True, text=True, check=True).stdout

    pkg = tmp_path / "mpen"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    assert git_state(pkg) is None  # not a checkout
    git("init", "-q")
    git("-c", "user.name=t", "-c", "user.email=t@t", "add", ".")
    assert git_state(pkg) is None  # nothing committed yet
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    assert git_state(pkg) == {"commit": git("rev-parse", "HEAD").strip(), "dirty": False}
    (pkg / "__init__.py").write_text("x = 1\n")
    assert git_state(pkg)["dirty"] is True
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "__init__.py").write_text("")  # untracked: not mpen's source in this checkout
    assert git_state(other) is None


def _model() -> MPENModel:
    cfg = MPENConfig(obs_dim=3, action_dim=3, past=2, future=2, state_dim=2)
    params = jax.tree.map(np.asarray, init_params(jax.random.PRNGKey(0), cfg))
    return MPENModel(cfg, params, Normalizer(np.zeros(3), np.ones(3)), [0, 1, 2])


def _strip(path: Path, name: str) -> None:
    doc = json.loads((path / name).read_text())
    del doc["provenance"]
    (path / name).write_text(json.dumps(doc))


def test_model_and_policy_directories_carry_it_and_load_without_it(tmp_path):
    model = _model()
    save_model(tmp_path / "m", model)
    doc = json.loads((tmp_path / "m" / CONFIG).read_text())
    assert doc["provenance"]["mpen"] == __version__ and "jax" in doc["provenance"]
    _strip(tmp_path / "m", CONFIG)  # an old model directory
    again = load_model(tmp_path / "m")
    assert again.config == model.config and "provenance" not in again.meta

    edges = np.array([[0.0], [0.0]])
    policy = Policy(
        RecallNet.from_model(model),
        [0, 1, 2],
        ["a", "b", "c"],
        TableController(edges, np.zeros(2), np.eye(2), np.arange(4) % 3),
    )
    save_policy(tmp_path / "p", policy)
    assert json.loads((tmp_path / "p" / "policy.json").read_text())["provenance"]["packages"]["numpy"]
    _strip(tmp_path / "p", "policy.json")
    loaded = load_policy(tmp_path / "p")
    np.testing.assert_array_equal(loaded.controller.table, policy.controller.table)


def test_run_json_carries_it_and_resuming_ignores_it(tmp_path):
    out = tmp_path / "run"
    args = ["reproduce", "--conditions", "full", "--trials", "1", "--budget", "2000", "--eval-runs", "2"]
    args += ["--set", "protocol.eval_cap=300", "--workers", "1", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.stderr
    run = json.loads((out / "run.json").read_text())
    prov = run["provenance"]
    assert prov["mpen"] == __version__ and prov["packages"]["jax"] == jax.__version__
    assert prov["jax"] == [provenance()["jax"]]  # the devices the tasks ran on
    if (ROOT / ".git").exists() and HAS_GIT:
        assert len(prov["git"]["commit"]) == 40
    # another commit wrote this run: resuming still finds its tasks and keeps the older record
    prov["git"] = {"commit": "0" * 40, "dirty": False}
    (out / "run.json").write_text(json.dumps(run))
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and "1 of 1 tasks already finished" in " ".join(again.stderr.split())
    run = json.loads((out / "run.json").read_text())
    assert run["earlier_provenance"][0]["git"]["commit"] == "0" * 40
    assert run["provenance"]["git"] != run["earlier_provenance"][0]["git"]
