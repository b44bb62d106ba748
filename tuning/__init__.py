"""The toolkit's edge: jobs built on :mod:`dobjax` (reproduction, tuning), their files and CLI."""
