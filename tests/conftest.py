"""Fixtures shared by every test folder: an in-process app client (helpers live in ``tests/helpers``)."""

from __future__ import annotations

import pytest

from tests.helpers.clients import make_client


@pytest.fixture(scope="module")
def client():
    with make_client() as c:
        yield c
