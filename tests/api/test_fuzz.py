"""Fuzzing of every route in the OpenAPI schema (schemathesis): no input makes the server answer 5xx."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from tests.api.server import LiveServer


@pytest.fixture()
def api_schema(server: LiveServer) -> schemathesis.BaseSchema:
    return schemathesis.openapi.from_url(server.base_url + "/openapi.json")


schema = schemathesis.pytest.from_fixture("api_schema")


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_no_input_makes_the_server_fail(case: schemathesis.Case, server: LiveServer) -> None:
    case.call_and_validate(base_url=server.base_url, headers=server.headers, checks=[not_a_server_error])
