"""Persistence for the workbench: episodes, steps, frames, predictions and skill-word counts."""

from .session import DatabaseError, init_db, make_engine, url_kind
from .store import Lease, LeaseLostError, Store
from .words import instruction_words

__all__ = [
    "DatabaseError",
    "Lease",
    "LeaseLostError",
    "Store",
    "init_db",
    "instruction_words",
    "make_engine",
    "url_kind",
]
