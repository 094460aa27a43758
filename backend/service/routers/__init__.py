"""One router per domain of the API (docs/api.md)."""
