"""The console scripts ``eaip-train``, ``eaip-evaluate`` and ``eaip-report`` (installed with
``pip install "eaip_torch[train]"``; ``python -m eaip_torch.cli.train`` is the same command).

Their Hydra configs ship inside the package, in :data:`CONFIG_DIR` (``eaip_torch/conf``). A user
adds config groups of their own with Hydra's ``--config-dir DIR`` (or ``hydra.searchpath``):
``DIR/model/mine.yaml`` becomes ``model=mine``. Every run writes into the folder the command runs
in (``outputs/``, see the ``paths`` group). Importing :mod:`eaip_torch` never imports this
package, so a controller gets no Hydra in its process.
"""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parents[1] / "conf"

__all__ = ["CONFIG_DIR"]
