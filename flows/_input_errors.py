"""Bad input fails a flow run with the one line the CLI would print, not with a traceback."""

from __future__ import annotations

import functools
import inspect
import logging
import typing
from collections.abc import Callable
from typing import ParamSpec, TypeVar, cast

P = ParamSpec("P")
R = TypeVar("R")


def fail_on_bad_input(fn: Callable[P, R]) -> Callable[P, R]:
    """Wrap a flow function so that a `RalpmrError` (a missing folder, a bad board size) ends its
    run FAILED with the error's own line as the state message, logged once as an error.

    Prefect would otherwise fail the run with ``Flow run encountered an exception: InputDataError:
    …`` and log the traceback three times in the run's logs, where the UI shows them. The capture
    flow does the same in its own body (it also names files of an ``OSError``).
    """

    @functools.wraps(fn)  # keeps the signature and docstring: the deployment's parameter form
    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        from prefect import get_run_logger
        from prefect.states import Failed

        from ralpmr.errors import RalpmrError

        try:
            return fn(*args, **kwargs)
        except RalpmrError as exc:
            get_run_logger().error("%s", exc)
            return cast(R, Failed(message=str(exc)))  # Prefect makes a returned state the run's

    # the annotations as objects: Prefect validates a run's parameters against them, and a flow
    # module's string annotations (``from __future__ import annotations``) would be looked up in
    # this module's namespace, where ``Annotated`` and ``Field`` are not
    run.__annotations__ = typing.get_type_hints(fn, include_extras=True)
    run.__signature__ = inspect.signature(fn, eval_str=True)  # type: ignore[attr-defined]
    return run


def retry_unless_bad_input(task, task_run, state) -> bool:
    """A task's ``retry_condition_fn``: retry what may pass the next time, never bad input.

    A :class:`~ralpmr.errors.RalpmrError` (a missing image, a folder with no board) fails the
    same way again: retrying it only delayed the one line by the retry delays (a capture's
    missing image by 1 s) and logged its traceback once more.  (Pre-op's input hash keeps its
    retries whatever failed: its files may still be arriving.)
    """
    from ralpmr.errors import RalpmrError

    return not isinstance(getattr(state, "data", None), RalpmrError)


class _BadInputWithoutTraceback(logging.Filter):
    """Keep the line, drop the traceback Prefect's engines attach to a run that failed on bad input."""

    def filter(self, record: logging.LogRecord) -> bool:
        from ralpmr.errors import RalpmrError

        if record.exc_info and isinstance(record.exc_info[1], RalpmrError):
            record.exc_info, record.exc_text = None, None
        return True


def quiet_bad_input_tracebacks() -> None:
    """Log a task or flow run that failed on bad input as one line, not with its traceback.

    Prefect's task engine logs ``Task run failed with exception: InputDataError(...)`` with the
    traceback, to the ``serve`` terminal and to the run's logs in the UI, although the error is
    the input's (a missing image), not the code's.  Other exceptions keep their tracebacks.
    Idempotent: the filter goes on Prefect's run loggers once.
    """
    for name in ("prefect.task_runs", "prefect.flow_runs"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, _BadInputWithoutTraceback) for f in logger.filters):
            logger.addFilter(_BadInputWithoutTraceback())
