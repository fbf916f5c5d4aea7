"""Job queue: the interface every backend implements, and the embedded backend (SQLite + worker processes)."""
