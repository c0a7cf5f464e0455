"""Training: expert demonstrations from the rig, the trainee database and the trainer's report.

- :mod:`twin.training.db`: :class:`~twin.training.db.TrainingDB` (SQLite, one file, a version table
  and its migrations), :class:`~twin.training.db.TrialRecord`.
- :mod:`twin.training.demos`: a recorded session (MCAP) -> a demonstration (``haptics.demos`` CSV),
  and the check of a folder of demonstrations (criteria, gate replay, stone reached).
- :mod:`twin.training.report`: the self-contained HTML report of a trainee or of the cohort.

The workflow is in ``docs/training.md``.
"""
