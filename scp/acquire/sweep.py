"""The sweep, in three parts (kept importable from here):

- :mod:`scp.acquire.journal` -- the crash-safe, exclusive trial journal
  (``<output>.journal/``, ``scp.journal/1``);
- :mod:`scp.acquire.runner` -- the runner that settles and measures each trial of a
  schedule on a GuardedRig (paper section 2.2);
- :mod:`scp.acquire.aggregate` -- the dataset and transients tables made from a journal.
"""

from scp.acquire.aggregate import (
    Aggregate,
    aggregate_trials,
    dataset_frame,
    plan_summary,
    transients_frame,
)
from scp.acquire.journal import (
    FSYNC_EVERY_S,
    JOURNAL_SCHEMA,
    TR_COLS,
    Journal,
    JournalWarning,
    journal_dir,
    schedule_hash,
)
from scp.acquire.runner import (
    MIN_POSE_COVERAGE,
    SweepRunner,
    SweepStats,
    TrialOutcome,
    pose_coverage,
    resolve_settle,
)

__all__ = [
    "FSYNC_EVERY_S", "JOURNAL_SCHEMA", "MIN_POSE_COVERAGE", "TR_COLS", "pose_coverage",
    "Aggregate", "Journal", "JournalWarning",
    "SweepRunner", "SweepStats", "TrialOutcome", "aggregate_trials", "dataset_frame",
    "journal_dir", "plan_summary", "resolve_settle", "schedule_hash", "transients_frame",
]
