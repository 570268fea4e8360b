"""ralpmr.io.json: one JSON object per file, or one line naming the file."""

from __future__ import annotations

import pytest

from ralpmr.errors import CaseError, InputDataError
from ralpmr.io.json import read_json_object


def test_reads_an_object(tmp_path):
    p = tmp_path / "a.json"
    p.write_text('{"b": [1, 2], "c": null}')
    assert read_json_object(p) == {"b": [1, 2], "c": None}


@pytest.mark.parametrize(
    "text, says",
    [
        (None, "no such thing"),
        ("{oops", "not readable JSON"),
        ("[1, 2]", "not a JSON object"),
        (b"\xff\xfe{", "not readable JSON"),
    ],
)
def test_bad_file_is_one_line_naming_it(tmp_path, text, says):
    p = tmp_path / "bad.json"
    if isinstance(text, bytes):
        p.write_bytes(text)
    elif text is not None:
        p.write_text(text)
    with pytest.raises(InputDataError) as exc:
        read_json_object(p, missing="no such thing")
    message = str(exc.value)
    assert message.startswith(f"{p}: ") and says in message and "\n" not in message


def test_error_class_is_the_callers(tmp_path):
    p = tmp_path / "case.json"
    p.write_text("3")
    with pytest.raises(CaseError, match="case.json: not a JSON object"):
        read_json_object(p, error=CaseError)
