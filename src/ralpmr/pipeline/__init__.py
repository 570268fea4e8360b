"""The pipeline layer: one module per job over the typed records of :mod:`ralpmr.pipeline.records`."""
