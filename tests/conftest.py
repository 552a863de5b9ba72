import pytest

from tcc_shared.contract.codec import Contract


@pytest.fixture(scope="session")
def contract() -> Contract:
    return Contract()
