"""``python -m eaip_torch.bench``: see `eaip_torch.bench`."""

import sys

from . import main

sys.exit(main())
