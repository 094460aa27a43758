"""The tests that take any database, collected again where the database is PostgreSQL."""

import inspect
from types import ModuleType


def any_database_tests(module: ModuleType, fixtures: set[str]) -> dict:
    """`module`'s tests with a parameter in `fixtures` (those that reach `db_url_any`), by name: a
    module's namespace given them collects them again, under its own folder's tier and fixtures."""
    return {
        name: test
        for name, test in vars(module).items()
        if name.startswith("test_") and fixtures & set(inspect.signature(test).parameters)
    }
