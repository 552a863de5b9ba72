import pytest

from tcu.codec import Contract


@pytest.fixture(scope="session")
def contract() -> Contract:
    return Contract()
