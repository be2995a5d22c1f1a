"""What the figures tell a reader: axes named and in their units, titles in words, 3-D tick
labels that do not run together; the Baxter task's progress and the console scripts' one-line
warnings. Tiny data with the Agg backend keeps the file to a few seconds."""

import itertools
import subprocess
import sys
import warnings

import pytest
import torch

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import eaip_torch as ep  # noqa: E402
from eaip_torch import plotting  # noqa: E402
from eaip_torch.experiment import ExperimentData, ViaPoint, toy_experiment_data  # noqa: E402


@pytest.fixture
def figures(monkeypatch):
    """Every figure saved while the test runs (the plotting functions close theirs)."""
    saved = []
    savefig = Figure.savefig

    def keep(self, *args, **kwargs):
        saved.append(self)
        return savefig(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return saved


@pytest.fixture(scope="module")
def toy():
    data = toy_experiment_data(
        observe="partial",
        n_train_per_object=3,
        n_test_per_object=1,
        length=100,
        n_novel_per_object=0,
        n_val_per_object=0,
    )
    model = ep.EnvironmentAdaptiveIP(
        observed_dofs=data.observed_dofs, n_basis=8, noise_var=1.0, env_noise_var=1.0
    )
    model.fit(data.train.demos, data.train.env, lengths=data.train.lengths)
    return model, data


def _panels(fig):
    return [ax for ax in fig.axes if ax.get_visible()]


def test_predictions_name_each_dof_with_its_unit(toy, figures, tmp_path):
    model, data = toy
    plotting.predictions_plot(model, data, tmp_path / "p.png", n_observed=20)
    (fig,) = figures
    axes = _panels(fig)
    assert [ax.get_ylabel() for ax in axes] == ["x (px)", "y (px)"]
    assert all(ax.get_xlabel() == "time step (of T = 100)" for ax in axes)
    assert [ax.get_title() for ax in axes] == ["x (observed)", "y (predicted)"]
    title = fig.get_suptitle()
    assert "observed x (DoF 0), the first 20 frames" in title
    assert "[0]" not in title  # no index list


def test_via_points_and_fig3_carry_units(toy, figures, tmp_path):
    model, data = toy
    plotting.via_points_plot(model, data, tmp_path / "v.png", 20, [ViaPoint(50, (1,), None)])
    plotting.fig3_generalisation(model, data, tmp_path / "f3.png", 20, n_draws=2)
    via, fig3 = figures
    (ax,) = _panels(via)
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("time step (of T = 100)", "y (px)")
    assert "observed x (DoF 0)" in via.get_suptitle()
    (ax,) = fig3.axes
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("X (px)", "Y (px)")
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert all(text.endswith(" px") for text in legend[: len(data.objects)]), legend


def test_many_dofs_get_a_grid_and_names_with_units(figures, tmp_path):
    # a recording's DoFs, named as in the schema: hands in m, joint angles in rad
    from eaip_torch.experiment import Split

    names = ["left_hand_x", "left_hand_y", "left_s0", "left_s1", "gripper_qx", "load"]
    g = torch.Generator().manual_seed(0)
    u = torch.linspace(0, 1, 40, dtype=torch.float64)
    demos = torch.stack(
        [torch.stack([torch.sin(u * (k + 1) + 0.1 * s) for k in range(6)], -1) for s in range(6)]
    )
    demos = demos + 0.01 * torch.randn(demos.shape, generator=g, dtype=torch.float64)
    split = Split(demos, None, torch.full((6,), 40), list(demos), ["a"] * 6)
    data = ExperimentData("npz", split, split, names, [0, 1])
    assert plotting.dof_units(data) == ["m", "m", "rad", "rad", "", ""]
    model = ep.InteractionPrimitive(observed_dofs=[0, 1], n_basis=6, noise_var=1.0)
    model.fit(demos)
    plotting.predictions_plot(model, data, tmp_path / "p.png", n_observed=10)
    (fig,) = figures
    assert len(fig.axes) == 8  # 2 rows of 4, the last two hidden
    labels = [ax.get_ylabel() for ax in _panels(fig)]
    units = ["left_hand_x (m)", "left_hand_y (m)", "left_s0 (rad)", "left_s1 (rad)"]
    assert labels == [*units, "gripper_qx", "load"]
    assert "left_hand_x, left_hand_y (DoFs 0, 1)" in fig.get_suptitle()


def test_dof_units_by_data_set_and_given():
    data = toy_experiment_data(
        n_train_per_object=1,
        n_test_per_object=1,
        length=50,
        n_novel_per_object=0,
        n_val_per_object=0,
    )
    assert plotting.dof_units(data) == ["px", "px"]
    data.name = "lasa"
    assert plotting.dof_units(data) == ["mm", "mm"]
    data.extras["dof_units"] = ["cm", "deg"]
    assert plotting.dof_units(data) == ["cm", "deg"]
    data.extras["dof_units"] = ["cm"]
    with pytest.raises(ValueError, match=r'extras\["dof_units"\] must hold one unit per DoF \(2\)'):
        plotting.dof_units(data)


# --- Baxter --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def baxter():
    pytest.importorskip("pytorch_kinematics")
    from eaip_torch.baxter.task import evaluate_task
    from eaip_torch.data.baxter import make_baxter_data

    data = make_baxter_data(seed=0, n_per_object=1, length=40, n_novel_per_object=1, progress=False)
    model = ep.EnvironmentAdaptiveIP(
        observed_dofs=list(range(6)), n_basis=8, noise_var=1.0, env_noise_var=1.0
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = evaluate_task(
            model, data, models=("eaip",), leave_one_out=False, gripper_via={"step": -1}
        )
    return data, results


def _overlap(boxes) -> bool:
    return any(a.overlaps(b) for a, b in itertools.combinations(boxes, 2))


def test_baxter_3d_panels_tick_labels_do_not_run_together(baxter, figures, tmp_path):
    from eaip_torch.baxter import task

    data, results = baxter
    task.fig6_training_data(data, tmp_path)
    task.fig7_predictions(results, data, tmp_path)
    task.fig_gripper_via(results, data, tmp_path)
    panels = [ax for fig in figures for ax in fig.axes if ax.name == "3d"]
    assert len(panels) == 5  # three objects in Fig 6, one panel each in Fig 7 and the via
    for ax in panels:
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
        assert ax.get_zlabel() == "height above the floor (m)"
        canvas = FigureCanvasAgg(ax.figure)  # the figure was closed: draw it again
        canvas.draw()
        renderer = canvas.get_renderer()
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            lo, hi = sorted(axis.get_view_interval())
            shown = [
                t
                for t, at in zip(axis.get_ticklabels(), axis.get_majorticklocs(), strict=True)
                if lo <= at <= hi
            ]
            assert 2 <= len(shown) <= 6
            assert not _overlap([t.get_window_extent(renderer) for t in shown]), [
                t.get_text() for t in shown
            ]
    fig7 = figures[1]
    assert "(EaIP)" in fig7.axes[0].get_title()
    assert fig7.axes[1].get_ylabel() == "gripper height above the floor (m)"


def test_baxter_task_shows_progress_and_names_the_prediction_it_warns_of(baxter, capsys):
    import copy

    from eaip_torch.baxter.task import evaluate_task

    data = copy.deepcopy(baxter[0])
    data.train.robot[..., 1] += 1.5  # the shoulder joint s1 beyond its upper limit (1.047 rad)
    model = ep.InteractionPrimitive(observed_dofs=list(range(6)), n_basis=6, noise_var=1.0)
    with pytest.warns(UserWarning, match=r"over raised_cabinet \(IP, novel 0\) violates") as rec:
        evaluate_task(model, data, models=("ip",), leave_one_out=False, progress=True)
    assert any("x its limit" in str(w.message) for w in rec)
    err = capsys.readouterr().err
    assert "Baxter task: fit and predict" in err
    assert "Baxter task: score" in err


# --- the console scripts' warnings ---------------------------------------------------------------
def test_console_scripts_print_a_warning_as_one_line():
    # a fresh process: the entry eaip-report runs, its main replaced by one that warns
    code = """if True:
        import sys, warnings
        from eaip_torch.cli import run_report as entry  # the console script's function
        import eaip_torch.cli.report as module
        shown = warnings.showwarning
        assert shown is warnings._showwarning_orig, "importing the CLI changed the display"

        def main():
            warnings.warn("predicted trajectory over chair violates the arm's limits")
            return 0

        module.main = main
        sys.exit(entry())
    """
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "UserWarning: predicted trajectory over chair violates the arm's limits\n"


def test_the_console_scripts_functions_are_not_shadowed_by_their_modules():
    # a fresh process: the function an entry point names stays that function after its
    # command ran once (importing a submodule sets the package's attribute of its name)
    code = """if True:
        import importlib, inspect, sys
        import eaip_torch.cli as cli
        entries = {n: getattr(cli, f"run_{n}") for n in ("train", "evaluate", "report")}
        for n in entries:
            importlib.import_module(f"eaip_torch.cli.{n}")  # what running the command does
        assert all(getattr(cli, f"run_{n}") is f for n, f in entries.items())
        assert all(inspect.isfunction(f) for f in entries.values())
        assert all(inspect.ismodule(getattr(cli, n)) for n in entries)
    """
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
