"""FAST test fixtures: the oracle tokenizer and a small fitted one (module-scoped)."""

import pytest

from .helpers import fit_small, load_oracle


@pytest.fixture(scope="module")
def oracle():
    return load_oracle()


@pytest.fixture(scope="module")
def fitted():
    return fit_small()
