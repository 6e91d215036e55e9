"""The shared path fixtures of tests/conftest.py."""

from pathlib import Path

import pytest

from tests import conftest


def test_repo_root_and_sample_logs(repo_root, sample_logs):
    assert (repo_root / "pyproject.toml").is_file()
    assert (sample_logs / "intersection.mcap").is_file()


def test_real_file_skips_with_the_places_looked(real_file):
    with pytest.raises(pytest.skip.Exception, match="no-such-recording.bin.*TRACELAB_REAL_DATA"):
        real_file("no-such-recording.bin")


def test_real_data_found_from_a_worktree(tmp_path):
    main, wt = tmp_path / "work" / "main", tmp_path / "work" / "wt" / "x"
    (main / ".git" / "worktrees" / "x").mkdir(parents=True)
    wt.mkdir(parents=True)
    (wt / ".git").write_text(f"gitdir: {main / '.git' / 'worktrees' / 'x'}\n")
    assert conftest.main_clone(wt) == main
    cands = conftest.real_data_candidates(wt)
    assert tmp_path / "work" / "shared" / "data" / "real" in cands
    assert conftest.main_clone(main) is None


def test_real_file_returns_an_existing_recording(real_file, real_data_dir):
    names = sorted(p.name for p in Path(real_data_dir).glob("*") if p.is_file()) if Path(real_data_dir).is_dir() else []
    if not names:
        pytest.skip(f"no optional real data in {real_data_dir}")
    assert real_file(names[0]).is_file()
