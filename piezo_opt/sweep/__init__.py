"""Design studies at scale.

Cases run on a process pool or a Dask cluster (:mod:`~piezo_opt.sweep.runner`), with an
append-only journal and resume (:mod:`~piezo_opt.sweep.journal`) and tidy CSV results
(:mod:`~piezo_opt.sweep.results`).
"""

from piezo_opt.sweep.journal import JOURNAL_SCHEMA_VERSION, Case, code_fingerprint, read_journal
from piezo_opt.sweep.results import SweepResult, read_sweep_csv
from piezo_opt.sweep.runner import ProgressBar, run_sweep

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
