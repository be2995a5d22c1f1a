"""scripts/robustness.py: the README table's writer (between its markers, atomically, nothing
else touched) and one cheap row computed for real, its fixed column checked against a direct
evaluation with the former defaults."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
from conftest import tol

import eaip_torch as ep
from eaip_torch.experiment import evaluate, toy_experiment_data

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "robustness.py"


@pytest.fixture(scope="module")
def rb():
    spec = importlib.util.spec_from_file_location("robustness_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _result(rb, row, model, setting, error, cov, **kw):
    return {
        "row": row,
        "label": {r.key: r.label for r in rb.ROWS}[row],
        "model": model,
        "setting": setting,
        "error": error,
        "coverage95": cov,
        "noise_var": 0.01 if setting == "fixed" else 0.04,
        **kw,
    }


def test_table_has_one_line_per_row_and_model(rb):
    results = [
        _result(rb, "toy_clean", "eaip", "fixed", 200.0, 0.97, env_noise_var=0.04),
        _result(rb, "toy_clean", "eaip", "auto", 180.0, 0.95, env_noise_var=0.02),
        _result(rb, "lasa", "ip", "fixed", 1.27, 0.76, worst=3.4, n_worse_10=16, n=35),
        _result(rb, "lasa", "ip", "auto", 0.9, 0.93, worst=1.2, n_worse_10=3, n=35),
    ]
    lines = rb.table(results).splitlines()
    assert len(lines) == 4 and lines[0].startswith("| data | model |")
    assert lines[2] == (
        "| toy, clean, 10 demos/object | EaIP | DTW (px) | 200 | 180 | 0.90 | 0.97 | 0.95 | "
        "0.04 | 0.02 |"
    )
    assert "| LASA" in lines[3] and "| IP | error / prior-error |" in lines[3]
    assert "1.270 (worst 3.40, 16/35 > 1.1) | 0.900 (worst 1.20, 3/35 > 1.1) | 0.71 |" in lines[3]
    assert lines[3].endswith("| 0.04 | – |")  # an IP has no sigma_e^2


def test_verdicts_name_where_a_target_is_missed(rb):
    results = [
        _result(rb, "toy_clean", "ip", "fixed", 100.0, 0.97),
        _result(rb, "toy_clean", "ip", "auto", 103.0, 0.996),
        _result(rb, "lasa", "ip", "fixed", 1.27, 0.76, worst=3.4, n_worse_10=16, n=35),
        _result(rb, "lasa", "ip", "auto", 0.6, 0.93, worst=1.05, n_worse_10=0, n=35),
    ]
    err, cov, target = rb.verdicts(results)
    assert err == (
        "Error, auto against fixed: auto is worse on 1 of 2: toy, clean, 10 demos/object IP "
        "(+3.0%)."
    )
    assert "1 of 2 rows; outside: toy, clean, 10 demos/object IP (1.00)." in cov
    assert target.endswith("mean 0.600, 0 of 35 above 1.1x (worst 1.05): met.")
    results[1]["error"] = 99.0
    assert rb.verdicts(results)[0].endswith("auto is at least as good on every row.")


def test_readme_between_the_markers_only(rb, tmp_path):
    readme = tmp_path / "README.md"
    head, tail = "# Title\n\nintro\n", "\n\n## Next\nkept\n"
    readme.write_text(f"{head}{rb.START}\nold table\n{rb.END}{tail}")
    rb.update_readme(readme, "| new |")
    assert readme.read_text() == f"{head}{rb.START}\n| new |\n{rb.END}{tail}"
    rb.update_readme(readme, "| newer |")  # again: idempotent in shape
    assert readme.read_text() == f"{head}{rb.START}\n| newer |\n{rb.END}{tail}"
    assert [p.name for p in tmp_path.iterdir()] == ["README.md"]  # no temporary left
    bad = tmp_path / "bad.md"
    bad.write_text(f"{rb.END}\nno start\n")
    with pytest.raises(SystemExit, match=r"has no <!-- robustness:start -->"):
        rb.update_readme(bad, "x")
    assert bad.read_text() == f"{rb.END}\nno start\n"


def test_one_cheap_row_for_real(rb):
    kwargs = {"n_train_per_object": 3, "n_test_per_object": 2, "length": 150}
    row = rb.Row("toy_tiny", "toy", "toy, tiny", kwargs)
    data = toy_experiment_data(observe="full", n_val_per_object=0, **kwargs)
    results = rb.run_row(row, data)
    assert [(r["model"], r["setting"]) for r in results] == [
        ("ip", "fixed"),
        ("ip", "auto"),
        ("eaip", "fixed"),
        ("eaip", "auto"),
    ]
    for r in results:
        assert math.isfinite(r["error"]) and r["error"] > 0 and 0 <= r["coverage95"] <= 1
        assert r["noise_var"] > 0
    # the fixed column is the former default, evaluated directly
    m = ep.EnvironmentAdaptiveIP([0, 1], noise_var=0.01, env_noise_var=None)
    m.fit(data.train.demos, data.train.env, lengths=data.train.lengths)
    (direct,) = evaluate(m, data, [rb.TOY_OBSERVED])
    fixed = results[2]
    # the same model and arithmetic on the same data: the same numbers, to a mean's rounding
    rel = tol(size=data.test.demos.shape[0] * data.test.demos.shape[1])
    assert fixed["error"] == pytest.approx(direct["dtw_mean"], rel=rel)
    assert fixed["coverage95"] == pytest.approx(direct["coverage95"], rel=rel)
    assert fixed["noise_var"] == 0.01


def test_the_shrinkage_columns_and_verdict_where_the_results_have_them(rb):
    results = [
        _result(rb, "toy_clean", "ip", "fixed", 100.0, 0.97),
        _result(rb, "toy_clean", "ip", "auto", 90.0, 0.88),
        _result(rb, "toy_clean", "ip", "shrink", 80.0, 0.93, cov_reg=0.01),
    ]
    lines = rb.table(results).splitlines()
    assert lines[0].endswith("| auto + cov_reg | coverage95 auto + cov_reg | cov_reg chosen |")
    assert lines[1] == "|" + "---|" * 13
    assert lines[2].endswith("| 0.04 | – | 80 | 0.93 | 0.01 |")
    shrink = rb.verdicts(results)[2]
    assert shrink == (
        'With cov_reg="auto" as well (opt-in): error at most auto\'s on 1 of 1 rows; coverage '
        "within [0.9, 0.99] on 1 of 1."
    )
    assert len(rb.verdicts(results[:2])) == 2  # no shrinkage results: no such line
