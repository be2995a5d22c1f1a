"""The benchmark: a thin wrapper of ``python -m eaip_torch.bench`` (see eaip_torch/bench/)."""

import sys

from eaip_torch.bench import main

if __name__ == "__main__":
    sys.exit(main())
