"""The result objects of the reproduce package: ``to_dict()`` gives metrics.json's entries."""

from pathlib import Path
from types import SimpleNamespace

from piezo_opt.studies.reproduce import (
    GeneralisationResult,
    ReproduceResult,
    Table3Metrics,
    table3_metrics,
)
from piezo_opt.studies.reproduce.noise import FreshNoiseTable

METRICS_KEYS = [
    "table3",
    "learning_filter",
    "saturated_fraction",
    "online_100hz",
    "unknown_trajectory",
    "online_settings",
    "generalisation",
    "table3_fresh_noise",
    "feedback",
    "warnings",
    "training",
    "seed",
    "quick",
    "freqs_hz",
    "models",
]


def _run(e_max, e_rms):
    return SimpleNamespace(e_max_um=e_max, e_rms_um=e_rms)


def test_table3_metrics_copies_the_cells_of_every_run():
    results = {"PID": {"10": _run(2.0, 1.0)}, "IFF+FB": {"10": _run(0.5, 0.25)}}
    metrics = table3_metrics(results)
    assert isinstance(metrics, Table3Metrics)
    d = metrics.to_dict()
    assert d == {
        "PID": {"10": {"e_max_um": 2.0, "e_rms_um": 1.0}},
        "IFF+FB": {"10": {"e_max_um": 0.5, "e_rms_um": 0.25}},
    }
    d["PID"]["10"]["e_rms_um"] = 9.0  # a copy: the result does not change
    assert metrics.to_dict()["PID"]["10"]["e_rms_um"] == 1.0


def test_generalisation_result_round_trips_the_study_dict_in_its_order():
    data = {
        "trajectories": {"sine 70 Hz": {"note": "n"}},
        "targets": {"offline_le_iff_fb": True},
        "ilc_runs": 2,
        "line_fraction": 0.8,
        "skipped": {"sine 50 Hz": "reason"},
    }
    result = GeneralisationResult(**data)
    assert result.to_dict() == data
    assert list(result.to_dict()) == list(data)


def _result(loop_design):
    online = SimpleNamespace(
        to_dict=lambda: {"online_100hz": {}, "unknown_trajectory": {}, "online_settings": {}}
    )
    return ReproduceResult(
        table3=Table3Metrics({"PID": {"10": {"e_max_um": 2.0, "e_rms_um": 1.0}}}),
        runs={},
        learning_filter={"10": {"gamma": 0.5}},
        saturated_fraction={"PID": {"10": 0.0}},
        online=online,
        generalisation=GeneralisationResult({}, {}, 1, 0.8, {}),
        fresh_noise=FreshNoiseTable({"10": {"floor_um": 3e-4}}, 10, 0.0025),
        feedback=SimpleNamespace(to_dict=lambda: {"bandwidth_hz": 300.0}),
        loop_design=loop_design,
        warnings=("w",),
        training={"n_samples": 10},
        seed=0,
        quick=True,
        freqs_hz=(10,),
        models={"OfflineRBFNN+FB": "offline_network.json"},
        out_dir=Path("out"),
    )


def test_reproduce_result_gives_metrics_json_keys_in_order():
    d = _result({}).to_dict()
    assert list(d) == METRICS_KEYS  # no loop_design for a plant with its own model
    assert d["warnings"] == ["w"] and d["freqs_hz"] == [10.0]
    assert isinstance(d["freqs_hz"][0], float)
    with_loop = list(_result({"reason": "PI"}).to_dict())
    assert with_loop == [*METRICS_KEYS[:9], "loop_design", *METRICS_KEYS[9:]]
    r = _result({})
    assert r.metrics_path == Path("out") / "metrics.json"
    assert r.report_path == Path("out") / "report.md"
