"""studies/industrial_benchmark/ib_fit.py: the IB log split, with and without further training episodes."""

from __future__ import annotations

import pandas as pd
from conftest import load_script

bench = load_script("studies/industrial_benchmark/ib_fit.py")


def test_further_training_episodes_leave_the_test_episodes_as_they_were(tmp_path):
    (tmp_path / "plain").mkdir()
    (tmp_path / "more").mkdir()
    train, test, _ = bench.make_log(tmp_path / "plain", 3, 4, 3, 20)
    train_more, test_more, cmd = bench.make_log(tmp_path / "more", 3, 4, 3, 20, extra=2)
    pd.testing.assert_frame_equal(pd.read_csv(test), pd.read_csv(test_more))  # the same rows, bit for bit
    assert sorted(pd.read_csv(test_more).episode.unique()) == [3]
    more = pd.read_csv(train_more)
    assert sorted(more.episode.unique()) == [0, 1, 2, 4, 5] and "--episodes 6" in cmd
    pd.testing.assert_frame_equal(more[more.episode < 3], pd.read_csv(train))
    assert bench.variant_names("plant, folds,plant, input noise 0.1") == [
        "plant, folds",
        "plant, input noise 0.1",
    ]


def pinned_values(opts: list[str]) -> dict[str, str]:
    """The values that a variant's options give the preset's pinned training flags."""
    assert opts[:2] == ["--preset", "plant"]
    return {f: opts[opts.index(f) + 1] for f in bench.EVERY_EPISODE if f in opts}


def test_variants_pin_the_preset_they_were_measured_against():
    """The variants of the preset from 2026-12-21 (every episode, 200 epochs, unweighted) pin its options, so
    they rerun as measured now that the preset weighs its targets over 300 epochs; the variant that became
    the preset pins exactly the preset's values; the pinned ones replace the base's flags."""
    from mpen.presets import PRESETS

    names = bench.variant_names("plant, every episode, 8 members,plant, every episode, 150 epochs")
    assert names == ["plant, every episode, 8 members", "plant, every episode, 150 epochs"]
    then = {"--val-fraction": "0", "--max-epochs": "200", "--patience": "200", "--noise-window": "0"}
    eight = bench.VARIANTS[names[0]]
    assert pinned_values(eight) == then and eight[-2:] == ["--restarts", "8"]
    opts = bench.VARIANTS[names[1]]
    assert pinned_values(opts) == {**then, "--max-epochs": "150", "--patience": "150"}
    now = PRESETS["plant"].options().split()  # the preset's own flags, as `mpen fit --help` lists them
    measured = pinned_values(bench.VARIANTS["plant, noise weights 25, 300 epochs"])
    assert {f: float(v) for f, v in measured.items()} == {f: float(now[now.index(f) + 1]) for f in then}
    assert measured == {**then, "--max-epochs": "300", "--patience": "300", "--noise-window": "25"}
    validated = bench.validated("--max-epochs", "150")
    assert validated.count("--max-epochs") == 1 and validated[validated.index("--max-epochs") + 1] == "150"
    assert validated[validated.index("--val-fraction") + 1] == "0.2"


def test_the_recorded_runs_name_the_log_they_ran_on():
    """studies/industrial_benchmark/results/ib-variance.json: every run's simulate command makes the log its
    log_seed names, its
    variant is one the benchmark still runs (its options then were the preset's of then, so they may read
    otherwise today), and it scores 26 horizons."""
    import json
    from pathlib import Path

    doc = json.loads(
        (
            Path(__file__).parents[1] / "studies" / "industrial_benchmark" / "results" / "ib-variance.json"
        ).read_text()
    )
    for run in doc["runs"]:
        assert run["protocol"]["simulate"].endswith(f"--seed {run['log_seed']}"), run["run"]
        assert run["variant"] in bench.VARIANTS and run["options"][:2] == ["--preset", "plant"], run["run"]
        assert len(run["mse"]) == len(run["mse_ridge"]) == 26, run["run"]
