"""The documentation site builds with `mkdocs build --strict` (a broken link, a missing page or
a docstring mkdocstrings cannot read fails it), and its API reference lists the public classes."""

from __future__ import annotations

import html
import inspect
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import eaip_torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    pytest.importorskip("mkdocstrings")
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def test_api_reference_lists_the_public_classes(site):
    html = (site / "reference" / "index.html").read_text()
    public = [n for n in eaip_torch.__all__ if inspect.isclass(getattr(eaip_torch, n))]
    assert len(public) >= 10
    # every public name of the package (classes and functions) has its own entry
    for name in eaip_torch.__all__:
        assert f'id="eaip_torch.{name}"' in html, name
    for qual in (
        "data.Recording",
        "data.load_npz",
        "data.read_rosbag",
        "experiment.ExperimentData",
        "training.HyperparameterLearner",
        "kinematics.BaxterLeftArm",
        "InteractionPrimitive.predict",
        "InteractionPrimitive.prepare",
        "StreamingPredictor.observe",
    ):
        assert f'id="eaip_torch.{qual}"' in html, qual
    # the docstrings, not just the names: eq numbers and argument tables come through
    assert "eq 14" in html and "observed_dofs" in html


def test_site_has_every_page_of_the_guide(site):
    for page in (
        "getting-started",
        "concepts",
        "choices",
        "via-points",
        "streaming",
        "noise",
        "commands",
        "results",
        "baxter",
        "lasa",
        "robustness",
        "performance",
        "tests",
        "mutation-report",
        "how-to/recordings",
        "how-to/hyperparameters",
        "how-to/sweeps",
        "how-to/real-time",
        "how-to/environment-likelihood",
        "examples",
        "figures",
        "changelog",
    ):
        assert (site / page / "index.html").is_file(), page
    concepts = (site / "concepts" / "index.html").read_text()
    for eq in ("eq 1", "eq 4", "eq 5", "eqs 7–8", "eqs 9–12", "eq 14", "eq 16", "eqs 17–19"):
        assert eq in concepts, eq
    # the examples are included from the files CI runs, not copied
    start = (site / "getting-started" / "index.html").read_text()
    assert "toy_experiment_data" in start and "--8&lt;--" not in start
    assert (site / "figures" / "lasa_GShape.png").is_file()
    assert "Unreleased" in (site / "changelog" / "index.html").read_text()


def test_the_reference_shows_defaults_schemas_and_module_overviews(site):
    """The rendered reference says what help() says: "auto" (not the constant's name) as a
    default, each parameter of a grouped docstring entry with its own default, the module
    overviews that class docstrings point to, and the recordings' schema as a table."""
    page = (site / "reference" / "index.html").read_text()
    text = html.unescape(re.sub(r"<[^>]+>", "", page))
    assert 'noise_var: float | str = "auto"' in text
    assert 'env_noise_var: float | str | None = "auto"' in text
    assert "AUTO" not in text
    # "n_basis, alpha_y, ...: the DMP" is one entry per name, with the signature's default
    row = re.search(r"<code>alpha_y</code>.*?</tr>", page, flags=re.S)
    assert row and "<code>25.0</code>" in row.group(0)
    assert not re.search(r"<td>\s*<code>\w+, \w+", page), "a grouped entry is left"
    for module in ("streaming", "noise", "evidence", "engine", "environment", "data.recordings"):
        assert f'id="eaip_torch.{module}"' in page, module
    schema = page[page.index('id="eaip_torch.data.recordings"') :]
    assert re.search(r"<th>field</th>\s*<th>shape</th>\s*<th>meaning</th>", schema)
    assert "<td>human_names, robot_names, env_names</td>" in schema
    assert "meta.json" in schema and "(S, T, n_h)" in schema
