"""The Dockerfile and the compose file cannot be built here (no Docker engine), so these tests keep them
honest: they parse, and every command, setting and port they name exists in the code."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from service import cli
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]


def _dockerfile_instructions() -> list[tuple[str, str]]:
    text = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    instructions = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        keyword, _, rest = line.partition(" ")
        instructions.append((keyword.upper(), rest.strip()))
    return instructions


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())


@pytest.fixture(scope="module")
def ftc_app():
    cli._build()
    return cli.app


def _assert_cli_accepts(app, argv: list[str]) -> None:
    """The command path exists and every long option given is one it declares."""
    assert argv[0] == "ftc"
    words = [w for w in argv[1:] if not w.startswith("--")]
    path: list[str] = []
    for word in words:  # command and sub-command names come first
        result = CliRunner().invoke(app, [*path, word, "--help"])
        if result.exit_code != 0:
            break
        path.append(word)
    assert path, f"no ftc command in {argv}"
    help_text = CliRunner().invoke(app, [*path, "--help"], terminal_width=200).output
    for option in (w for w in argv if w.startswith("--")):
        assert option in help_text, f"`ftc {' '.join(path)}` has no option {option}"


def test_dockerfile_parses_and_follows_the_deployment_rules() -> None:
    instructions = _dockerfile_instructions()
    keywords = [k for k, _ in instructions]
    known = {"FROM", "ARG", "ENV", "RUN", "WORKDIR", "COPY", "USER", "EXPOSE", "VOLUME", "HEALTHCHECK", "CMD"}
    assert set(keywords) <= known
    assert keywords[0] in {"FROM", "ARG"}
    base = next(rest for k, rest in instructions if k == "FROM")
    assert re.fullmatch(r"python:3\.11-slim(\S*)?", base)
    users = [rest for k, rest in instructions if k == "USER"]
    assert users and users[-1] not in {"root", "0"}
    runs = " ".join(rest for k, rest in instructions if k == "RUN")
    assert "torch==${TORCH_VERSION}" in runs and "TORCH_VERSION=2.13.0" in " ".join(
        rest for k, rest in instructions if k == "ARG"
    )
    assert runs.index("torch==") < runs.index("pip install .")  # torch before the project, as the README says
    healthcheck = next(rest for k, rest in instructions if k == "HEALTHCHECK")
    assert "/healthz" in healthcheck
    assert "FTC_API_KEY" not in (ROOT / "Dockerfile").read_text()  # no key baked into images


def test_dockerfile_command_and_port_match_the_cli_and_settings(ftc_app) -> None:
    instructions = _dockerfile_instructions()
    import json

    cmd = json.loads(next(rest for k, rest in instructions if k == "CMD"))
    _assert_cli_accepts(ftc_app, cmd)
    assert cmd[:2] == ["ftc", "serve"]
    exposed = next(rest for k, rest in instructions if k == "EXPOSE")
    assert exposed == cmd[cmd.index("--port") + 1] == str(Settings().port)
    env_text = " ".join(rest for k, rest in instructions if k == "ENV")
    for name in re.findall(r"\b(FTC_[A-Z_]+)=", env_text):
        assert name.removeprefix("FTC_").lower() in Settings.model_fields, name


def test_compose_services_commands_and_settings_exist(compose, ftc_app) -> None:
    services = compose["services"]
    assert {"postgres", "migrate", "controller", "simulator"} <= set(services)
    assert "healthcheck" in services["postgres"]
    assert services["migrate"]["command"] == ["ftc", "db", "upgrade"]
    assert services["controller"]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert services["controller"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name, service in services.items():
        if name == "postgres":
            continue
        command = service["command"]
        argv = shlex.split(command) if isinstance(command, str) else [str(w) for w in command]
        _assert_cli_accepts(ftc_app, argv)
        for variable in service.get("environment", {}):
            assert variable.removeprefix("FTC_").lower() in Settings.model_fields, variable
        assert service.get("env_file") == ".env"


def test_compose_keeps_secrets_in_the_env_file(compose) -> None:
    text = (ROOT / "docker" / "compose.yaml").read_text()
    assert "FTC_API_KEY" not in text
    example = (ROOT / "docker" / "ftc.env.example").read_text()
    assert "FTC_API_KEY=" in example and "POSTGRES_PASSWORD=" in example
    assert "docker/.env" in (ROOT / ".gitignore").read_text()


def test_compose_ports_and_urls_agree(compose) -> None:
    services = compose["services"]
    port = str(Settings().port)
    assert services["controller"]["ports"] == [f"{port}:{port}"]
    sim = [str(w) for w in services["simulator"]["command"]]
    assert sim[sim.index("--controller") + 1] == f"http://controller:{port}"
    scenario = sim[sim.index("--scenario") + 1]
    assert (ROOT / scenario.removeprefix("/app/")).is_file(), scenario
    url = services["controller"]["environment"]["FTC_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://") and "@postgres:5432/" in url
