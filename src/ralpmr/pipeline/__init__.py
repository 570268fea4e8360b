"""The pipeline layer: typed records over the library stages (issue #15).

``record`` — :class:`~ralpmr.pipeline.record.CaptureRecord`, the capture folder layout.
``score`` — :func:`~ralpmr.pipeline.score.score_registration`, the one residual scorer.
"""
