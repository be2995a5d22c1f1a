import pytest
import torch

from eaip_torch.data.toy import make_toy_data


@pytest.fixture(scope="session")
def toy():
    return make_toy_data(seed=0)


@pytest.fixture(scope="session")
def small_toy():
    return make_toy_data(n_train_per_object=4, n_test_per_object=2, length=120, seed=3)


def random_psd(d: int, rank: int, generator: torch.Generator) -> torch.Tensor:
    f = torch.randn(d, rank, dtype=torch.float64, generator=generator)
    return f @ f.T
