"""The README: short, honest about the install, every link inside the repository, and its
results written by the tooling between its markers (eaip-report --update-readme), never typed."""

from __future__ import annotations

import importlib
import json
import re
from pathlib import Path

import pytest

report = importlib.import_module("eaip_torch.cli.report")  # (eaip_torch.cli.report: the entry)

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def test_the_readme_is_short_and_installs_from_a_clone():
    assert len(README.splitlines()) <= 250
    assert "make run" in README and "make test" in README
    # no release is published: no command that installs the package from an index
    assert not re.search(r"pip install\s+\"?eaip_torch\b", README)
    assert 'pip install ".[all]"' in README and "make wheel" in README


def test_every_relative_link_of_the_readme_exists():
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", README)
    local = [u for u in links if "://" not in u]
    assert local, "the README links to its docs"
    for u in local:
        assert not u.startswith(("/", "..")), f"{u} points outside the repository"
        assert (ROOT / u).exists(), u


def test_no_development_history_in_the_readme_or_the_docs():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    history = re.compile(r"\bsessions?\b|\bhelpers?\b|\bissue \d+|load average", re.IGNORECASE)
    for page in pages:
        if page.name == "mutation-report.md":  # survivors' diffs quote the code
            continue
        hits = history.findall(page.read_text(encoding="utf-8"))
        assert not hits, (page.relative_to(ROOT), hits)


def _sweep(tmp_path: Path) -> Path:
    """Four jobs of a toy-like sweep (IP/EaIP x full/partial, position space, clean), metrics
    only: what eaip-report reads."""
    sweep = tmp_path / "2030-01-01_00-00-00"
    dtw = {
        ("ip", "full"): 900,
        ("ip", "partial"): 880,
        ("eaip", "full"): 190,
        ("eaip", "partial"): 200,
    }
    for i, ((model, observe), base) in enumerate(dtw.items()):
        job = sweep / f"{i}_model={model},data.observe={observe}"
        job.mkdir(parents=True)
        rows = [
            {
                "split": "test",
                "observed": n,
                "dtw_mean": base - n / 10,
                "dtw_std": 10.0,
                "coverage95": 0.95,
                "phase_error": 0.02,
            }
            for n in (25, 100, 300)
        ]
        meta = {"model": model, "observe": observe, "obs_space": "position", "noise_std": 0.0}
        (job / "metrics.json").write_text(json.dumps({"meta": meta, "rows": rows}))
    return sweep


def test_make_readme_writes_the_headline_and_the_full_tables_between_the_markers(tmp_path):
    sweep = _sweep(tmp_path)
    start, end = report.START, report.END
    readme, page = tmp_path / "README.md", tmp_path / "docs" / "results.md"
    page.parent.mkdir()
    readme.write_text(f"# head\n{start}\nSTALE TABLE\n{end}\ntail\n")
    page.write_text(f"# page\n{start}\n{end}\nmore\n")
    args = [str(sweep), "--no-figures", "--update-readme", str(readme)]
    assert report.main([*args, "--update-results", str(page)]) == 0
    doc = readme.read_text()
    assert doc.startswith(f"# head\n{start}\n") and doc.endswith(f"\n{end}\ntail\n")
    body = doc.split(start)[1].split(end)[0]
    assert f"sweep `{sweep.name}`" in body and "[docs/results.md](docs/results.md)" in body
    # the headline: the lengths it shows, each cell from the sweep (EaIP full at 100: 190 - 10)
    assert r"| model | observe | t\*=25 | t\*=100 | t\*=300 | coverage95 @100 |" in body
    assert "| EaIP | full | 188 ± 10 | 180 ± 10 | 160 ± 10 | 0.95 |" in body
    assert "| IP | partial | 878 ± 10 | 870 ± 10 | 850 ± 10 | 0.95 |" in body
    assert "STALE TABLE" not in body and len(body.splitlines()) < 25
    full = page.read_text()
    assert full.startswith(f"# page\n{start}\nProduced by `make readme`") and "more" in full
    assert "## DTW distance" in full and "## The paper's claims, measured" in full
    # again: the same shape, nothing left over
    assert report.main([*args, "--update-results", str(page)]) == 0
    assert readme.read_text() == doc and page.read_text() == full
    assert sorted(p.name for p in tmp_path.iterdir()) == [sweep.name, "README.md", "docs"]


def test_a_file_without_the_markers_is_refused_and_left_as_it_is(tmp_path):
    sweep = _sweep(tmp_path)
    bad = tmp_path / "README.md"
    bad.write_text(f"no markers\n{report.END}\n{report.START}\n")  # the wrong order
    with pytest.raises(SystemExit, match="has no <!-- results:start -->"):
        report.main([str(sweep), "--no-figures", "--update-readme", str(bad)])
    assert bad.read_text() == f"no markers\n{report.END}\n{report.START}\n"


def test_the_readme_results_are_the_tooling_s():
    body = README.split(report.START)[1].split(report.END)[0]
    assert body.lstrip().startswith("Produced by `make readme` (sweep `")
    assert "| EaIP | partial |" in body
