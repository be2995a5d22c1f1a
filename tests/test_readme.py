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


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_the_readme_python_runs_as_written(tmp_path, monkeypatch):
    """The README's code, as a user pastes it: the first prediction (fit, predict, save and
    load, in a scratch folder), then its via-points and joint limits on that prediction, then
    the stream with the controller's names stood in for by five frames of a test
    demonstration. Each does what the README says of it."""
    import torch

    blocks = _python_blocks()
    assert len(blocks) == 3, "the README's python blocks changed: update this test"
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(blocks[0], "README first prediction", "exec"), ns)
    data, pred, model = ns["data"], ns["pred"], ns["model"]
    b = data.test.demos.shape[0]
    assert pred.mean.shape == pred.std.shape == (b, 500, 2) and pred.t_star.shape == (b,)
    assert (tmp_path / "eaip.pt").is_file() and model.is_fitted

    exec(compile(blocks[1], "README via-points", "exec"), ns)
    spread = data.train.demos.std(0).amax(0)  # each DoF's spread, px
    want = data.test.demos[:, 250, 1:]
    # noise_var=1e-6 puts the mean within about 1e-3 of the DoF's spread (condition's
    # docstring): 10 times that
    assert bool(((ns["via"].mean[:, 250, 1:] - want).abs() <= 1e-2 * spread[1:]).all())
    goal = (ns["goal"].mean[:, -1] - data.test.demos[:, -1]).abs()
    assert bool((goal <= 1e-2 * spread).all())
    y = ns["safe"].mean[..., 1]
    assert bool(ns["report"].converged) and float(y.min()) >= -20.0 and float(y.max()) <= 250.0

    demo = data.test.demos[0]
    frames = iter(range(5))
    now = {"i": 0}

    def person_is_moving():
        now["i"] = next(frames, None)
        return now["i"] is not None

    ns.update(
        object_height=data.test.env[0],
        goal_position=demo[-1, 1:],  # the robot DoFs' goal
        person_is_moving=person_is_moving,
        read_hand_positions=lambda: demo[now["i"], :1],
        read_joints=lambda: demo[now["i"], 1:],
    )
    stream_block = blocks[2]
    last = stream_block.rindex("stream.reset()")
    exec(compile(stream_block[:last], "README stream", "exec"), ns)
    got = ns["pred"]
    assert got.mean.shape == (500, 2) and bool(torch.isfinite(got.std).all())
    assert float((got.mean[-1, 1:] - demo[-1, 1:]).abs().max()) <= 1e-2 * float(spread[1])
    exec(compile(stream_block[last:], "README stream reset", "exec"), ns)
