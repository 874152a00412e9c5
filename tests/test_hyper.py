"""Hyper-parameter sweep (piezo_opt.studies.hyper): grid, the quick sweep, its files, resume."""

import json
import math
import shutil

import numpy as np
import pytest

from piezo_opt.studies.hyper import (
    MAX_STEP_FRACTION,
    QUICK_GRID,
    QUICK_SETTINGS,
    HyperGrid,
    HyperSettings,
    build_bundle,
    cross_validate,
    format_summary,
    hyper_cases,
    run_hyper,
    summarise,
)
from piezo_opt.sweep.journal import read_journal
from piezo_opt.sweep.results import read_sweep_csv

FREQS = [f"{f:g}Hz" for f in QUICK_SETTINGS.freqs_hz]
#: Columns that are wall times: they differ between a run and its resumed copy.
TIMES = {"cv_fit_time_s", "fit_time_s", "online_time_s", "case_time_s"}
POSITIVE = [
    "cv_sse_per_sample_v2",
    "cv_train_sse_per_sample_v2",
    "train_sse_per_sample_v2",
    "train_rms_v",
    "e_rms_geomean_um",
    "online_e_rms_first_um",
    "online_e_rms_final_um",
    "online_e_rms_best_um",
    *(f"e_{m}_um_{k}" for m in ("max", "rms") for k in FREQS),
]


@pytest.fixture(scope="module")
def quick_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("hyper")
    result = run_hyper(out, quick=True, workers=1)
    return out, result


# -- grid and settings -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_hidden": (0, 7)}, "n_hidden values must be integers >= 1"),
        ({"n_hidden": (7.5,)}, "n_hidden values must be integers"),
        ({"n_hidden": (True,)}, "n_hidden values must be integers"),
        ({"n_hidden": ()}, "n_hidden is empty"),
        ({"n_hidden": (7, 7)}, "repeated"),
        ({"lam": (-1e-6,)}, r"lam values must lie in \[0"),
        ({"lam": (math.nan,)}, "lam values must lie in"),
        ({"lam": (math.inf,)}, "lam values must lie in"),
        ({"step_fraction": (0.0,)}, r"step_fraction values must lie in \(0, 2\)"),
        ({"step_fraction": (-0.5,)}, "step_fraction values must lie in"),
        ({"step_fraction": (MAX_STEP_FRACTION,)}, "step_fraction values must lie in"),
        ({"step_fraction": ("0.5",)}, "step_fraction values must be numbers"),
    ],
)
def test_bad_grid_values_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HyperGrid(**kwargs)


def test_grid_not_a_sequence_raises():
    with pytest.raises(TypeError, match="must be a sequence"):
        HyperGrid(n_hidden=7)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"k_folds": 1},
        {"samples_per_freq": 0},
        {"online_runs": 1},
        {"online_periods": 1},
        {"max_iter": 2.5},
        {"freqs_hz": ()},
        {"freqs_hz": (10.0, -1.0)},
        {"shuffle": 1},
    ],
)
def test_bad_settings_raise(kwargs):
    with pytest.raises(ValueError, match="HyperSettings"):
        HyperSettings(**kwargs)


def test_run_hyper_rejects_bad_arguments(tmp_path):
    with pytest.raises(TypeError, match="grid must be a HyperGrid"):
        run_hyper(tmp_path, grid={"n_hidden": (7,)})
    with pytest.raises(TypeError, match="quick must be True or False"):
        run_hyper(tmp_path, quick="yes")
    with pytest.raises(ValueError, match="seed must be an integer"):
        run_hyper(tmp_path, seed=1.5)
    with pytest.raises(ValueError, match="not both"):
        run_hyper(tmp_path, workers=2, scheduler="tcp://localhost:8786")
    assert not any(tmp_path.iterdir())


def test_cases_cover_the_grid_once():
    grid = HyperGrid(n_hidden=(7, 12), lam=(0.0, 1e-3, 0.1), step_fraction=(0.5,))
    cases = hyper_cases(grid)
    assert [c.case_id for c in cases][:3] == ["J07-lam0", "J07-lam0.001", "J07-lam0.1"]
    assert {(c.params["n_hidden"], c.params["lam"]) for c in cases} == {
        (j, lam) for j in grid.n_hidden for lam in grid.lam
    }
    assert len(cases) == grid.n_cases == 6 and grid.n_rows == 6


# -- cross-validation: a check that must hold ------------------------------------------------
def test_cross_validation_scores_held_out_samples():
    # On real data a held-out fold may score below the training folds by chance (random folds
    # of a periodic signal test interpolation), so "CV >= train" is no theorem. On targets
    # that are pure noise, independent of X, nothing can be learned: a model fitted with 90
    # parameters to 200 samples fits part of the noise (training MSE below its variance)
    # and can only lose on unseen samples (held-out MSE near or above it). A fold scored on
    # its own training samples would show the training MSE instead.
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.0, 1.0, size=(300, 4)) * [40.0, 1e4, 1e7, 1e10]
    U = 5.0 + rng.normal(0.0, 1.0, 300)
    settings = HyperSettings(samples_per_freq=75, k_folds=3, max_iter=60)
    cv = cross_validate(X, U, 15, 0.0, settings, seed=0)
    var = float(np.var(U))
    assert cv["cv_n_failed"] == 0
    assert cv["cv_train_sse_per_sample_v2"] < var
    assert cv["cv_sse_per_sample_v2"] > 0.9 * var
    assert cv["cv_sse_per_sample_v2"] > 1.2 * cv["cv_train_sse_per_sample_v2"]


# -- the quick sweep -------------------------------------------------------------------------
def test_cv_columns_are_the_cross_validation_of_the_rebuilt_bundle(quick_sweep):
    # CV >= train is no theorem on real data (see above), so the table's CV columns are
    # checked against the CV itself: the same seed rebuilds the same bundle bit for bit, and
    # its cross-validation for one (n_hidden, λ) gives the row's numbers
    _, result = quick_sweep
    row = result.rows[-1]
    bundle = build_bundle(seed=0, settings=QUICK_SETTINGS, step_fractions=QUICK_GRID.step_fraction)
    config, _ = read_journal(result.journal_path)
    assert bundle.fingerprint() == config["bundle_sha256"]
    cv = cross_validate(bundle.X, bundle.U, row["n_hidden"], row["lam"], QUICK_SETTINGS, seed=0)
    for key, value in cv.items():
        if key not in TIMES:
            assert row[key] == value, key


def test_quick_sweep_rows_cover_grid_with_finite_positive_values(quick_sweep):
    _, result = quick_sweep
    grid = QUICK_GRID
    assert result.n_ok == grid.n_cases and result.n_failed == 0
    rows = result.rows
    assert len(rows) == grid.n_rows
    assert sorted((r["n_hidden"], r["lam"], r["step_fraction"]) for r in rows) == sorted(
        (j, lam, a) for j in grid.n_hidden for lam in grid.lam for a in grid.step_fraction
    )
    for col in [*POSITIVE, "cv_sse_per_sample_std_v2", "fit_time_s", "case_time_s"]:
        assert col in result.columns
        values = np.array([r[col] for r in rows], dtype=float)
        assert np.all(np.isfinite(values)), col
        assert np.all(values >= 0), col
        if col in POSITIVE:
            assert np.all(values > 0), col
    for r in rows:
        assert r["status"] == "ok" and r["error"] == ""
        assert r["online_stop_reason"] in ("converged", "diverging", "n_runs")
        assert 1 <= r["online_best_run"] <= QUICK_SETTINGS.online_runs
        assert r["online_e_rms_best_um"] <= min(
            r["online_e_rms_first_um"], r["online_e_rms_final_um"]
        )
        assert r["fit_iterations"] <= QUICK_SETTINGS.max_iter * 4  # ≤ 3 refinement rounds
        # an identity of the full fit: SSE / N = RMS²
        assert r["train_sse_per_sample_v2"] == pytest.approx(r["train_rms_v"] ** 2, rel=1e-9)
    # per-(n_hidden, λ) columns are shared by the rows of one case, η only changes online
    for cid in {r["case_id"] for r in rows}:
        case_rows = [r for r in rows if r["case_id"] == cid]
        assert len({r["cv_sse_per_sample_v2"] for r in case_rows}) == 1
        assert len({r["e_rms_um_100Hz"] for r in case_rows}) == 1
        assert len({r["online_e_rms_first_um"] for r in case_rows}) == 1


def test_quick_sweep_writes_its_files(quick_sweep):
    out, result = quick_sweep
    for name in ("hyper.csv", "hyper_summary.json", "hyper_cv_sse.png", "hyper_closed_loop.png"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "hyper.csv").read_bytes().count(b"\n") == len(result.rows) + 1
    summary = json.loads((out / "hyper_summary.json").read_text())
    assert summary["kind"] == "hyper_summary"
    assert summary["n_ok"] == QUICK_GRID.n_cases and summary["failures"] == {}
    best = summary["best_by_cv_sse"]
    cv = {(r["n_hidden"], r["lam"]): r["cv_sse_per_sample_v2"] for r in result.rows}
    assert best["cv_sse_per_sample_v2"] == min(cv.values())
    assert best["step_fraction"] in QUICK_GRID.step_fraction
    on = summary["best_by_online_e_rms"]
    assert on["online_e_rms_final_um"] == min(r["online_e_rms_final_um"] for r in result.rows)
    assert set(summary["cv_sse_by_n_hidden"]) == {"0", "0.1"}
    config, _ = read_journal(out / "hyper_journal.jsonl")
    assert config["grid"] == QUICK_GRID.to_dict() and config["quick"] is True
    assert config["settings"] == QUICK_SETTINGS.to_dict() and len(config["bundle_sha256"]) == 64
    text = format_summary(result.rows, summary)
    assert "best by CV SSE: J = " in text


def test_resume_after_partial_run_gives_the_same_table(quick_sweep, tmp_path):
    out, result = quick_sweep
    journal = (out / "hyper_journal.jsonl").read_bytes().splitlines(keepends=True)
    assert len(journal) == 1 + QUICK_GRID.n_cases
    # an interrupted sweep: the header and all but the last case
    (tmp_path / "hyper_journal.jsonl").write_bytes(b"".join(journal[:-1]))
    with pytest.raises(FileExistsError):
        run_hyper(tmp_path, quick=True, workers=1)
    resumed = run_hyper(tmp_path, quick=True, workers=1, resume=True)
    assert resumed.n_skipped == QUICK_GRID.n_cases - 1
    assert resumed.columns == result.columns

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in TIMES} for r in rows]

    assert strip(resumed.rows) == strip(result.rows)
    assert strip(read_sweep_csv(tmp_path / "hyper.csv")) == strip(read_sweep_csv(out / "hyper.csv"))
    with pytest.raises(ValueError, match="different sweep configuration"):
        run_hyper(tmp_path, quick=True, seed=1, workers=1, resume=True)


def test_failed_cases_do_not_break_summary_and_figures(quick_sweep, tmp_path):
    from piezo_opt.plotting.hyper import plot_closed_loop, plot_cv_sse

    _, result = quick_sweep
    failed_id = result.rows[0]["case_id"]
    failed = {
        "case_id": failed_id,
        "status": "failed",
        "error": "FitError: IPOPT failed",
        "n_hidden": result.rows[0]["n_hidden"],
        "lam": result.rows[0]["lam"],
    }
    rows = [failed] + [r for r in result.rows if r["case_id"] != failed_id]
    summary = summarise(rows)
    assert summary.n_failed == 1 and summary.failures == {failed_id: failed["error"]}
    assert summary.n_ok == QUICK_GRID.n_cases - 1
    assert "failed: FitError" in format_summary(rows, summary)
    for plot in (plot_cv_sse, plot_closed_loop):
        plot(rows).savefig(tmp_path / f"{plot.__name__}.png")
        plot([failed]).savefig(tmp_path / f"{plot.__name__}_none.png")
    nothing = summarise([failed])
    assert nothing.best_by_cv_sse is None and nothing.best_by_online_e_rms is None
    json.dumps(nothing.to_dict(), allow_nan=False)


def test_cli_sweep_hyper_resumed_prints_the_table(quick_sweep, tmp_path, capsys):
    """``piezo-opt sweep hyper`` (the study's one front door; was studies/hyper_sweep.py)."""
    from piezo_opt.cli import main

    out, _ = quick_sweep
    dest = tmp_path / "hyper"
    shutil.copytree(out, dest)
    # everything is in the journal: --resume runs no case and prints the table
    argv = ["sweep", "hyper", "--out", str(dest), "--quick", "--resume", "--workers", "1"]
    assert main([*argv, "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "best by final online e_rms" in text and f"{QUICK_GRID.n_cases} from the journal" in text


def test_summary_object_is_what_the_file_holds(quick_sweep):
    """``summarise`` returns a HyperSummary; the file is its plain form plus the run's facts."""
    from piezo_opt.studies.hyper import HyperSummary

    out, result = quick_sweep
    summary = summarise(result.rows)
    assert isinstance(summary, HyperSummary) and summary.wall_time_s is None
    saved = json.loads((out / "hyper_summary.json").read_text())
    run_keys = ["wall_time_s", "n_resumed", "config", "feedback_gains"]
    assert list(saved) == ["schema_version", "kind", *summary.to_dict(), *run_keys]
    assert {k: saved[k] for k in summary.to_dict()} == summary.to_dict()
    assert format_summary(result.rows, summary) == format_summary(result.rows, saved)
