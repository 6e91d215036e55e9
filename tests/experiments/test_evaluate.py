import json

from tracelab.cli.app import main


def test_evaluate_json_report_has_the_documented_keys(tmp_path, capsys):
    out = tmp_path / "report.json"
    assert main(["evaluate", "--tracks", "120", "--seed", "3", "--json", str(out), "--plots", str(tmp_path / "plots"), "-q"]) == 0
    rep = json.loads(out.read_text())
    assert set(rep["timings_s"]) >= {"reconstruction", "clustering", "modeling", "online_reconstruction_step",
                                     "online_classification_step"}
    assert all(v > 0 for v in rep["timings_s"].values())
    assert 0.9 <= rep["clustering_purity"] <= 1.0
    assert rep["final_accuracy"] >= 0.9
    assert set(rep["classification_time_s"]) == {"S_left", "S_straight", "S_right"}
    for v in rep["classification_time_s"].values():
        assert {"median", "p90"} <= set(v)
    run = rep["runs"]["time"]
    assert "baseline" in run and run["other_rule"]["rule"] == "nearest"
    assert (tmp_path / "plots" / "classification_times_time.png").stat().st_size > 1000


def test_evaluate_bad_arguments_exit_2(capsys):
    assert main(["evaluate", "--tracks", "3"]) == 2
    assert main(["evaluate", "--along", "space"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--along" in err
