"""Log lines carry the records' context (plant, adaptation, policy), as text or as JSON."""

from __future__ import annotations

import io
import json
import logging

import pytest

from service.logs import ContextFormatter, JsonFormatter, configure_logging, formatter


def _record(**extra: object) -> logging.LogRecord:
    record = logging.LogRecord(
        "service.control.plant", logging.INFO, __file__, 1, "plant %s: %s", ("p1", "x"), None
    )
    for name, value in extra.items():
        setattr(record, name, value)
    return record


def test_text_lines_end_with_the_context_fields() -> None:
    line = ContextFormatter().format(_record(plant_id="p1", adaptation_id=7))
    assert line.endswith("INFO service.control.plant: plant p1: x [plant_id=p1 adaptation_id=7]")
    assert "[" not in ContextFormatter().format(_record())


def test_json_lines_are_one_object_with_the_context() -> None:
    entry = json.loads(JsonFormatter().format(_record(plant_id="p1", policy_id=3)))
    assert entry["message"] == "plant p1: x"
    assert entry["level"] == "INFO" and entry["logger"] == "service.control.plant"
    assert entry["plant_id"] == "p1" and entry["policy_id"] == 3
    assert "adaptation_id" not in entry


def test_json_lines_keep_the_traceback() -> None:
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        import sys

        record = logging.LogRecord("x", logging.ERROR, __file__, 1, "failed", (), sys.exc_info())
    entry = json.loads(JsonFormatter().format(record))
    assert "RuntimeError: boom" in entry["exc_info"]


def test_configure_logging_routes_extra_fields_into_the_output(monkeypatch: pytest.MonkeyPatch) -> None:
    stream = io.StringIO()
    monkeypatch.setattr("sys.stderr", stream)
    root = logging.getLogger()
    saved = list(root.handlers), root.level
    try:
        configure_logging("INFO", "json")
        logging.getLogger("service.test").info("fault event", extra={"plant_id": "p9", "adaptation_id": 2})
    finally:
        for handler in list(root.handlers):
            root.removeHandler(handler)
        for handler in saved[0]:
            root.addHandler(handler)
        root.setLevel(saved[1])
    entry = json.loads(stream.getvalue().strip().splitlines()[-1])
    assert entry["plant_id"] == "p9" and entry["adaptation_id"] == 2


def test_an_unknown_format_is_refused() -> None:
    with pytest.raises(ValueError):
        formatter("xml")
