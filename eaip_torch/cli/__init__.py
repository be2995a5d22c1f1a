"""The console scripts ``eaip-train``, ``eaip-evaluate`` and ``eaip-report`` (installed with
``pip install "eaip_torch[train]"``; ``python -m eaip_torch.cli.train`` is the same command).

The entry points are ``run_train``, ``run_evaluate`` and ``run_report`` (each names the extra a
bare install lacks, then runs its module's ``main``): named apart from the modules
``eaip_torch.cli.train`` etc., whose import would otherwise replace a function of the same name.

Their Hydra configs ship inside the package, in `CONFIG_DIR` (``eaip_torch/conf``). A user
adds config groups of their own with Hydra's ``--config-dir DIR`` (or ``hydra.searchpath``):
``DIR/model/mine.yaml`` becomes ``model=mine``. Every run writes into the folder the command runs
in (``outputs/``, see the ``paths`` group). Importing `eaip_torch` never imports this
package, so a controller gets no Hydra in its process.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import warnings
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parents[1] / "conf"

__all__ = ["CONFIG_DIR", "evaluate", "report", "train"]


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """How the console scripts show a warning: one line, ``Category: message``, without the
    library's source line, printed above a running progress bar. Only the scripts set it (in
    ``_run``); importing eaip_torch leaves Python's warning display as it is."""
    stream = sys.stderr if file is None else file
    text = f"{category.__name__}: {message}"
    try:
        try:
            from tqdm import tqdm
        except ImportError:
            stream.write(text + "\n")
        else:
            tqdm.write(text, file=stream)
    except OSError:  # stderr gone: a warning is lost, as with Python's own display
        pass


def _run(command: str, module: str, needs: tuple[str, ...]):
    """Run ``eaip_torch.cli.<module>.main``, or say which extra to install (a bare install has
    torch and numpy only) instead of a traceback from deep inside an import."""
    missing = [m for m in needs if importlib.util.find_spec(m) is None]
    if missing:
        print(
            f"{command} needs {', '.join(missing)}, which this install lacks: "
            f'pip install "eaip_torch[train]" (or "eaip_torch[all]")',
            file=sys.stderr,
        )
        return 2
    mod = importlib.import_module(f"eaip_torch.cli.{module}")
    take = getattr(mod, "take_checkpoint", None)
    if take is not None:  # as ``python -m``: a path's ``=`` and ``,`` are not Hydra syntax
        sys.argv = take(sys.argv)
    warnings.showwarning = _show_warning
    return mod.main()


def run_train():
    """``eaip-train``: see :mod:`eaip_torch.cli.train`."""
    return _run("eaip-train", "train", ("hydra", "omegaconf", "tqdm"))


def run_evaluate():
    """``eaip-evaluate``: see :mod:`eaip_torch.cli.evaluate`."""
    return _run("eaip-evaluate", "evaluate", ("hydra", "omegaconf", "tqdm"))


def run_report():
    """``eaip-report``: see :mod:`eaip_torch.cli.report` (figures need matplotlib)."""
    return _run("eaip-report", "report", ())
