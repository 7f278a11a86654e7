"""The OpenAPI document names operations the way client generators expect: ``<tag>-<route name>``."""

from __future__ import annotations

from service import __version__
from service.api.main import create_app
from service.settings import Settings


def test_operation_ids_are_tag_and_route_name_and_unique(tmp_path) -> None:
    app = create_app(Settings(api_key="k", data_dir=tmp_path))
    operations = [op for path in app.openapi()["paths"].values() for op in path.values()]
    ids = [op["operationId"] for op in operations]
    assert len(ids) == len(set(ids))
    for op in operations:
        tag = op["tags"][0]
        assert op["operationId"].startswith(f"{tag}-"), op["operationId"]
    assert "plants-step" in ids and "faults-report_fault" in ids


def test_the_document_carries_the_package_version(tmp_path) -> None:
    app = create_app(Settings(api_key="k", data_dir=tmp_path))
    assert app.openapi()["info"]["version"] == __version__
