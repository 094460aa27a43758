"""The store's tests that take any database (tests/unit/db/test_store.py), on a real PostgreSQL server."""

import pytest

from tests.support.databases import any_database_tests
from tests.unit.db import test_store as on_sqlite

url, store = on_sqlite.url, on_sqlite.store  # the fixtures they take their database through
globals().update(any_database_tests(on_sqlite, {"db_url_any", "url", "store"}))


@pytest.fixture
def db_url_any(postgres_server):
    return postgres_server()
