"""The package's one way to quiet Lightning (imported only where Lightning is used).

Lightning prints banners and tips at INFO level ("GPU available: False", "💡 Tip: ...") and
warns about things a user of this package cannot act on (a DataLoader's worker count on data
that live in memory, a logging interval longer than an epoch of 8 steps).
"""

from __future__ import annotations

import logging
import warnings

_LOGGERS = ("lightning", "lightning.pytorch", "lightning.fabric")
_MESSAGES = (
    ".*does not have many workers.*",
    ".*(GPU|TPU|HPU).*available.*",
    ".*LeafSpec.*",
    ".*TensorBoardLogger.*",
    ".*exists and is not empty.*",  # expected when a run resumes into its own folder
)


class quiet_lightning:
    """Lightning's banners, tips and warnings a user cannot act on, off.

    Used as a context manager, the logger levels and warning filters are restored on exit::

        with quiet_lightning():
            trainer.fit(module)

    Called on its own, ``quiet_lightning()``, the settings stay for the rest of the process.
    """

    def __init__(self) -> None:
        self._loggers = [logging.getLogger(n) for n in _LOGGERS]
        self._levels = [lg.level for lg in self._loggers]
        for lg in self._loggers:
            lg.setLevel(logging.WARNING)
        self._caught = warnings.catch_warnings()
        self._caught.__enter__()
        for message in _MESSAGES:
            warnings.filterwarnings("ignore", message)
        try:
            from lightning.fabric.utilities.warnings import PossibleUserWarning
        except ImportError:  # pragma: no cover - an older Lightning
            pass
        else:
            warnings.filterwarnings("ignore", category=PossibleUserWarning)

    def __enter__(self) -> quiet_lightning:
        return self

    def __exit__(self, *exc) -> None:
        self._caught.__exit__(*exc)
        for lg, level in zip(self._loggers, self._levels):
            lg.setLevel(level)
