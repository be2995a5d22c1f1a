"""``python -m eaip_torch.bench``: see :mod:`eaip_torch.bench`."""

import sys

from . import main

sys.exit(main())
