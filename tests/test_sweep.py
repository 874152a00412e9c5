import functools
import io
import json
import math

import numpy as np
import pytest
import sweep_cases

from piezo_opt.plant.params import StageParams
from piezo_opt.plant.variation import StageVariation, draw_stage
from piezo_opt.sweep.journal import Case, read_journal
from piezo_opt.sweep.results import read_sweep_csv
from piezo_opt.sweep.runner import ProgressBar, run_sweep

CASES = [Case(f"c-{i:03d}", {"seed": 100 + i, "scale": 0.5 * (i + 1)}) for i in range(6)]
CONFIG = {"study": "toy", "n": 6}


@pytest.fixture(scope="module")
def cluster():
    import distributed  # in the test extra: a missing install fails, not skips

    with distributed.LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
    ) as cl:
        yield cl


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted in-process run of the toy sweep and its CSV bytes."""
    folder = tmp_path_factory.mktemp("reference")
    result = run_sweep(
        sweep_cases.toy_rows, CASES, folder / "journal.jsonl", workers=1, config=CONFIG
    )
    return result, result.write_csv(folder / "table.csv").read_bytes()


def expected_rows(case):
    return [
        {"case_id": case.case_id, "status": "ok", "error": "", **case.params, **row}
        for row in sweep_cases.toy_rows(case)
    ]


def test_rows_are_the_function_rows_with_case_params(reference):
    result, csv_bytes = reference
    assert result.rows == [row for case in CASES for row in expected_rows(case)]
    assert (result.n_ok, result.n_failed, result.n_skipped) == (6, 0, 0)
    assert result.columns == [
        "case_id",
        "status",
        "error",
        "seed",
        "scale",
        "k",
        "value",
        "square",
        "positive",
    ]
    assert type(result.rows[0]["value"]) is float  # numpy float64 converted
    header, first = csv_bytes.decode().splitlines()[:2]
    assert header == "case_id,status,error,seed,scale,k,value,square,positive"
    row = result.rows[0]
    cells = ["c-000", "ok", "", "100", "0.5", "0", repr(row["value"]), repr(row["square"])]
    assert first == ",".join([*cells, str(row["positive"])])


def test_csv_reads_back_exactly(reference, tmp_path):
    result, _ = reference
    rows = read_sweep_csv(result.write_csv(tmp_path / "t.csv"))
    assert rows == result.rows
    assert type(rows[0]["seed"]) is int and type(rows[0]["positive"]) is bool


def test_process_pool_and_dask_give_identical_tables(reference, cluster, tmp_path):
    ref, ref_csv = reference
    pool = run_sweep(sweep_cases.toy_rows, CASES, tmp_path / "pool.jsonl", workers=2, config=CONFIG)
    dask = run_sweep(
        sweep_cases.toy_rows,
        CASES,
        tmp_path / "dask.jsonl",
        scheduler=cluster.scheduler_address,
        config=CONFIG,
    )
    for result in (pool, dask):
        assert result.rows == ref.rows
        assert result.n_ok == 6
        assert result.write_csv(tmp_path / "t.csv").read_bytes() == ref_csv
    # the journal holds every case, once, with the same rows
    config, entries = read_journal(tmp_path / "dask.jsonl")
    assert config == CONFIG
    assert sorted(entries) == [c.case_id for c in CASES]
    assert entries["c-004"]["rows"] == expected_rows(CASES[4])


def test_resume_after_interruption_runs_only_the_missing_cases(reference, tmp_path):
    ref, ref_csv = reference
    markers = tmp_path / "markers"
    markers.mkdir()
    func = functools.partial(sweep_cases.toy_rows_marked, str(markers))
    journal = tmp_path / "journal.jsonl"
    first = run_sweep(func, CASES[:2] + CASES[4:5], journal, workers=1, config=CONFIG)
    assert first.n_ok == 3
    calls = []
    result = run_sweep(
        func,
        CASES,
        journal,
        workers=2,
        resume=True,
        config=CONFIG,
        progress=lambda *a: calls.append(a),
    )
    assert result.n_skipped == 3 and result.n_ok == 6
    assert sweep_cases.marker_counts(markers) == {c.case_id: 1 for c in CASES}
    assert result.rows == ref.rows
    assert result.write_csv(tmp_path / "t.csv").read_bytes() == ref_csv
    # progress counts the resumed cases: the three that ran report 4, 5, 6 of 6
    assert sorted(c[0] for c in calls) == [4, 5, 6]
    assert {c[2] for c in calls} == {"c-002", "c-003", "c-005"}
    assert all(c[1] == 6 and c[3] == "ok" for c in calls)
    # nothing left to run: everything from the journal
    again = run_sweep(func, CASES, journal, resume=True, config=CONFIG)
    assert again.n_skipped == 6 and again.rows == ref.rows
    assert sweep_cases.marker_counts(markers) == {c.case_id: 1 for c in CASES}


def test_resume_ignores_a_torn_last_line(reference, tmp_path):
    ref, _ = reference
    journal = tmp_path / "journal.jsonl"
    run_sweep(sweep_cases.toy_rows, CASES, journal, workers=1, config=CONFIG)
    data = journal.read_bytes()
    last_start = data.rstrip(b"\n").rfind(b"\n") + 1
    journal.write_bytes(data[: last_start + 40])  # a crash in the middle of the last line
    torn_id = json.loads(data[last_start:])["case_id"]
    with pytest.warns(UserWarning, match="damaged last line"):
        result = run_sweep(
            sweep_cases.toy_rows, CASES, journal, workers=1, resume=True, config=CONFIG
        )
    assert result.n_skipped == 5 and result.rows == ref.rows
    # the torn bytes are gone: the journal reads cleanly and holds every case once
    lines = journal.read_bytes().splitlines()
    assert len(lines) == 7 and all(json.loads(line) for line in lines)
    assert json.loads(lines[-1])["case_id"] == torn_id


def test_a_failing_case_is_recorded_and_the_others_complete(tmp_path):
    journal = tmp_path / "journal.jsonl"
    func = functools.partial(sweep_cases.toy_rows_failing, ("c-002",))
    result = run_sweep(func, CASES, journal, workers=2)
    assert (result.n_ok, result.n_failed) == (5, 1)
    failed = [r for r in result.rows if r["case_id"] == "c-002"]
    assert failed == [
        {
            "case_id": "c-002",
            "status": "failed",
            "error": "ValueError: mode shift too large for c-002",
            "seed": 102,
            "scale": 1.5,
        }
    ]
    assert result.failures == {"c-002": "ValueError: mode shift too large for c-002"}
    ok = [r for r in result.rows if r["case_id"] != "c-002"]
    assert ok == [row for c in CASES if c.case_id != "c-002" for row in expected_rows(c)]
    _, entries = read_journal(journal)
    assert entries["c-002"]["status"] == "failed"
    assert "toy_rows_failing" in entries["c-002"]["traceback"]
    # the table has the row keys of the other cases; the failed row leaves them empty
    rows = read_sweep_csv(result.write_csv(tmp_path / "t.csv"))
    assert rows[6] == {**failed[0], "k": None, "value": None, "square": None, "positive": None}
    # resume keeps the failure; retry_failed runs it again (now it succeeds)
    kept = run_sweep(sweep_cases.toy_rows, CASES, journal, resume=True)
    assert kept.n_failed == 1 and kept.n_skipped == 6
    retried = run_sweep(sweep_cases.toy_rows, CASES, journal, resume=True, retry_failed=True)
    assert (retried.n_ok, retried.n_failed, retried.n_skipped) == (6, 0, 5)
    assert retried.rows == [row for c in CASES for row in expected_rows(c)]
    assert read_journal(journal)[1]["c-002"]["status"] == "ok"


def test_a_worker_killed_mid_case_costs_only_that_case(tmp_path):
    """SIGKILL of one pool worker: its case is rerun alone, fails again, is recorded; the
    innocent case that shared the broken pool is rerun and the sweep finishes."""
    journal = tmp_path / "journal.jsonl"
    func = functools.partial(sweep_cases.toy_rows_killing, ("c-002",))
    result = run_sweep(func, CASES, journal, workers=2)
    assert (result.n_ok, result.n_failed) == (5, 1)
    assert list(result.failures) == ["c-002"]
    assert result.failures["c-002"].startswith("WorkerDied: the worker process running")
    ok = [r for r in result.rows if r["case_id"] != "c-002"]
    assert ok == [row for c in CASES if c.case_id != "c-002" for row in expected_rows(c)]
    _, entries = read_journal(journal)  # valid, every case in it once
    assert sorted(entries) == [c.case_id for c in CASES]
    assert journal.read_bytes().count(b"\n") == 1 + len(CASES)
    # the failure is kept on resume and a fixed function runs it on retry
    retried = run_sweep(sweep_cases.toy_rows, CASES, journal, resume=True, retry_failed=True)
    assert retried.rows == [row for c in CASES for row in expected_rows(c)]


def test_cases_run_with_one_blas_thread_and_the_counts_are_restored(tmp_path):
    """A case sees one OpenBLAS thread wherever it runs (here: the process set to 2)."""
    from piezo_opt.blas import openblas_libraries

    libs = openblas_libraries()
    if not libs:
        pytest.skip("no OpenBLAS found in this process")
    before = [get() for get, _ in libs]
    try:
        for _, set_threads in libs:
            set_threads(2)
        two = [get() for get, _ in libs]
        case = Case("c-000", {"seed": 1})
        result = run_sweep(sweep_cases.blas_threads, [case], tmp_path / "j.jsonl", workers=1)
        assert [get() for get, _ in libs] == two
    finally:
        for (_, set_threads), n in zip(libs, before, strict=True):
            set_threads(int(n))
    assert result.n_ok == 1 and len(result.rows) >= len(libs)
    assert {row["threads"] for row in result.rows} == {1}


def test_malformed_rows_fail_their_case(tmp_path):
    for i, func in enumerate((sweep_cases.returns_a_dict, sweep_cases.returns_an_array_value)):
        result = run_sweep(func, CASES[:2], tmp_path / f"j{i}.jsonl", workers=1)
        assert result.n_failed == 2
        assert (
            result.rows[0]["error"]
            == [
                "TypeError: func must return a list of dicts (one per row), got dict",
                "TypeError: row 0['x'] = array([0., 0.]) (ndarray) is not None, bool, int, "
                "float or str",
            ][i]
        )


def test_existing_journal_without_resume_raises(tmp_path):
    journal = tmp_path / "journal.jsonl"
    run_sweep(sweep_cases.toy_rows, CASES[:2], journal, workers=1)
    before = journal.read_bytes()
    with pytest.raises(FileExistsError, match=r"journal\.jsonl already exists.*resume=True"):
        run_sweep(sweep_cases.toy_rows, CASES, journal, workers=1)
    assert journal.read_bytes() == before


def test_resume_with_another_configuration_raises(tmp_path):
    journal = tmp_path / "journal.jsonl"
    run_sweep(sweep_cases.toy_rows, CASES[:2], journal, workers=1, config=CONFIG)
    with pytest.raises(ValueError, match=r"different sweep configuration: n: journal 6, now 7"):
        run_sweep(sweep_cases.toy_rows, CASES, journal, resume=True, config={**CONFIG, "n": 7})
    other = [Case("c-000", {"seed": 1})]
    with pytest.raises(ValueError, match=r"case 'c-000' was journalled with params"):
        run_sweep(sweep_cases.toy_rows, other, journal, resume=True, config=CONFIG)


def test_corrupt_journal_before_the_last_line_raises(tmp_path):
    journal = tmp_path / "journal.jsonl"
    run_sweep(sweep_cases.toy_rows, CASES[:3], journal, workers=1)
    lines = journal.read_bytes().splitlines(keepends=True)
    journal.write_bytes(b"".join([lines[0], b'{"case_id": "c-0\n', *lines[2:]]))
    with pytest.raises(ValueError, match="line 2 is corrupt"):
        run_sweep(sweep_cases.toy_rows, CASES, journal, resume=True)


def test_bad_arguments_raise(tmp_path):
    j = tmp_path / "j.jsonl"
    with pytest.raises(TypeError, match=r"cannot be pickled.*top-level function"):
        run_sweep(lambda case: [], CASES, j)
    with pytest.raises(ValueError, match="'c-000' appears more than once"):
        run_sweep(sweep_cases.toy_rows, [CASES[0], CASES[0]], j)
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        run_sweep(sweep_cases.toy_rows, CASES, j, workers=0)
    with pytest.raises(ValueError, match="not both"):
        run_sweep(sweep_cases.toy_rows, CASES, j, workers=2, scheduler="tcp://x:1")
    with pytest.raises(TypeError, match="config must be JSON data"):
        run_sweep(sweep_cases.toy_rows, CASES, j, config={"f": object()})
    assert not j.exists()
    with pytest.raises(ValueError, match="reserved key"):
        Case("a", {"status": 1})
    with pytest.raises(ValueError, match="non-empty string"):
        Case("", {})
    with pytest.raises(TypeError, match=r"params\['x'\]"):
        Case("a", {"x": {1, 2}})
    assert Case("a", {"x": np.float64(0.5), "v": (1, 2)}).params == {"x": 0.5, "v": [1, 2]}


def test_progress_bar_prints_counts_and_eta():
    out = io.StringIO()
    bar = ProgressBar(stream=out, width=10)
    bar(3, 10, "c-002", "ok")  # two cases came from the journal
    bar(4, 10, "c-003", "failed")
    bar(10, 10, "c-009", "ok")
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("[###.......] 3/10 c-002 ok  ETA ")
    assert lines[1].startswith("[####......] 4/10 c-003 failed  ETA ")
    assert lines[1].endswith("(1 failed)")
    assert lines[2] == "[##########] 10/10 c-009 ok  (1 failed)"


def test_stage_cases_in_worker_processes(tmp_path):
    """Drawn stages tracking a 10 Hz sine under a fixed integrator, in two spawned workers."""
    var = StageVariation(resonance_factor=(0.9, 1.1))
    func = functools.partial(sweep_cases.stage_case, var, 4, 25.0)
    cases = [Case(f"stage-{i:04d}", {"index": i}) for i in range(2)]
    result = run_sweep(func, cases, tmp_path / "j.jsonl", workers=2, config={"seed": 4})
    assert result.n_ok == 2, result.failures
    direct = sweep_cases.stage_case(var, 4, 25.0, cases[1])[0]
    assert result.rows[1] == {
        "case_id": "stage-0001",
        "status": "ok",
        "error": "",
        "index": 1,
        **direct,
    }
    for row, case in zip(result.rows, cases, strict=True):
        drawn = draw_stage(var, StageParams(), 4, case.params["index"])[1]
        assert row["mode_freq_hz"] == drawn["mode_freq_hz"]
        assert math.isfinite(row["e_rms_um"]) and 1.0 < row["e_rms_um"] < 15.0
        assert row["n_saturated"] == 0


def test_code_fingerprint_is_stable_and_hex():
    from piezo_opt.sweep.journal import code_fingerprint

    a, b = code_fingerprint(), code_fingerprint()
    assert a == b and len(a) == 16
    int(a, 16)


def test_a_pool_that_breaks_between_two_submissions_keeps_the_case_queued():
    """The race behind a killed worker: the pool breaks after the last wait, so submit raises."""
    from collections import deque
    from concurrent.futures.process import BrokenProcessPool

    from piezo_opt.sweep.runner import _submit

    class BreaksOnSecondSubmit:
        def __init__(self):
            self.n = 0

        def submit(self, fn, *args):
            self.n += 1
            if self.n == 2:
                raise BrokenProcessPool("a child process terminated abruptly")
            return object()

    queue, pending = deque(CASES[:3]), {}
    assert _submit(BreaksOnSecondSubmit(), queue, pending, 2) is True
    assert list(pending.values()) == [CASES[0]]
    assert list(queue) == list(CASES[1:3])  # the case not submitted is first again


def test_a_function_the_workers_cannot_import_raises_a_clear_error(tmp_path, monkeypatch):
    """The workers unpickle the function on their first case: an import error there is a
    RuntimeError naming the case, and the journal keeps what finished."""
    import sys
    import types

    module = types.ModuleType("sweep_cases_only_here")
    exec("def rows(case):\n    return [{'x': 1.0}]\n", module.__dict__)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    with pytest.raises(RuntimeError, match="could not run on a worker process"):
        run_sweep(module.rows, CASES[:3], tmp_path / "j.jsonl", workers=2)
