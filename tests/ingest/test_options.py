"""Every ingest option is validated where it enters (issue 14, deliverable 6)."""

from __future__ import annotations

import pytest

import tracelab.ingest as ingest
from tracelab.cli.app import main
from tracelab.errors import UsageError

SMALL = "sample_logs/small.csv"


@pytest.mark.parametrize(
    ("opts", "match"),
    [
        ({"frame_rat": 30}, "unknown ingest option 'frame_rat' \\(did you mean 'frame_rate'\\?\\)"),
        ({"salvge": True}, "did you mean 'salvage'"),
        ({"zzz": 1}, "unknown ingest option 'zzz' \\(known: "),
        ({"frame_rate": 0}, "frame_rate must be a number > 0"),
        ({"frame_rate": -30}, "frame_rate must be a number > 0"),
        ({"fps": float("nan")}, "fps must be a number > 0"),
        ({"gate": 0}, "gate must be a number > 0"),
        ({"birth_hits": 1.5}, "birth_hits must be a whole number > 0"),
        ({"chunk_size": 0}, "chunk_size must be a whole number > 0"),
        ({"max_chunk_bytes": -1}, "max_chunk_bytes must be a whole number > 0"),
        ({"time": "stamp"}, "time must be one of"),
        ({"nonfinite": "keep"}, "nonfinite must be 'error' or 'drop'"),
        ({"format": "xls"}, "unknown input format"),
        ({"min_area": -1}, "min_area must be a number >= 0"),
    ],
)
def test_bad_options_are_refused_before_reading(opts, match):
    with pytest.raises(UsageError, match=match):
        ingest.iter_chunks(SMALL, **opts)


def test_cli_refuses_bad_values(tmp_path, capsys):
    for argv in (["ingest", SMALL, "--frame-rate", "0"], ["ingest", SMALL, "--max-tracks", "0"],
                 ["simulate", str(tmp_path / "out.txt"), "--tracks", "3"],
                 ["simulate", str(tmp_path / "out.mcap"), "--format", "csv", "--tracks", "3"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "Traceback" not in err and len([ln for ln in err.splitlines() if ln.startswith("error:")]) == 1
    assert not (tmp_path / "out.txt").exists() and not (tmp_path / "out.mcap").exists()


def test_run_ingest_option_typo_is_refused(capsys):
    assert main(["run", SMALL, "--ingest-option", "frame_rat=30", "--session", "/nonexistent/never-created"]) == 2
    assert "did you mean 'frame_rate'" in capsys.readouterr().err


def test_an_option_of_another_kind_of_input_is_reported_not_dropped_silently():
    plain = ingest.iter_chunks("sample_logs/small.mcap")
    with_rate = ingest.iter_chunks(["sample_logs/small.mcap", "sample_logs/small.bag", SMALL], frame_rate=30, topics=["/tracks"])
    a = list(plain)
    b = list(with_rate)
    warns = with_rate.summary["warnings"]
    said = [w for w in warns if "not used" in w]
    # frame_rate is a table's option: said for the MCAP and the bag (each format once), not for the CSV;
    # topics is a log's: said for the CSV
    assert any("small.mcap" in w and "frame_rate applies to track tables, not to mcap inputs" in w for w in said), warns
    assert any("small.bag" in w and "frame_rate" in w and "bag inputs" in w for w in said), warns
    assert any("small.csv" in w and "topics applies to robot logs" in w for w in said), warns
    assert len(said) == 3
    n = len(a[0])
    assert sum(len(d) for d in b) > n and b[0].x[:n].tolist() == a[0].x.tolist()  # the MCAP read as without it
    assert not [w for w in plain.summary["warnings"] if "not used" in w]


def test_run_takes_frame_rate_like_ingest(capsys):
    assert main(["run", SMALL, "--frame-rate", "0", "--session", "/nonexistent/never-created"]) == 2
    err = capsys.readouterr().err
    assert "frame_rate must be a number > 0" in err and "Traceback" not in err
