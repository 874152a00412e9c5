"""Design studies at scale.

Cases run on a process pool or a Dask cluster, with an append-only journal, resume and
tidy CSV results.
"""

from piezo_opt.sweep.runner import (
    JOURNAL_SCHEMA_VERSION,
    Case,
    ProgressBar,
    SweepResult,
    code_fingerprint,
    read_journal,
    read_sweep_csv,
    run_sweep,
)

__all__ = [
    "JOURNAL_SCHEMA_VERSION",
    "Case",
    "ProgressBar",
    "SweepResult",
    "code_fingerprint",
    "read_journal",
    "read_sweep_csv",
    "run_sweep",
]
