"""``ftc demo``: the whole story on one machine, from a fresh clone (what ``make demo`` runs).

1. Set up the data directory (``.ftc`` by default) and bring the embedded SQLite library to the schema
   head (what ``ftc db upgrade`` does).
2. Train a small library when the library lacks it -- the nominal policy and a few catalogue faults, the
   leaks among them -- with ``ftc train`` (progress bars; policies already in the library are kept, so a
   second run starts at once).
3. Start the controller (``ftc serve``, one uvicorn worker) on a free loopback port with a freshly
   generated API key passed through the environment, and a fine-tuning budget small enough for a demo.
4. Fly the plant on ``scenarios/demo-leak.yaml``: a nominal flight, an abrupt leak, its diagnosis; the
   controller buffers, ranks its library, adapts (online fine-tuning) and consolidates the result.
5. Print the story -- the candidates and their scores, the chosen policy, the reward before the fault,
   right after it and after the adaptation -- write the telemetry and the figure, stop the controller.

With ``--keep`` the controller is left running after the story, with its dashboard (``/ui``): the command
prints the dashboard's URL and where the API key is (the key of ``<data dir>/api_key``, mode 0600, or
``FTC_API_KEY`` when set; never the key itself), and stops the controller on Ctrl-C.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import typer

from service.commands.simulate import format_identification_line

#: Catalogue faults the demo library holds besides the nominal policy: two leaks (the demo's fault, a
#: leak in tank 0, is left out so that the controller must rank), a pump and a valve fault.
DEMO_LIBRARY_FAULTS = (0, 10, 11, 13, 5)
DEMO_TRAIN_STEPS = 20_000
DEMO_FINETUNE_STEPS = 15_000
DEMO_BUFFER_STEPS = 500
DEFAULT_SCENARIO = Path("scenarios/demo-leak.yaml")
DEMO_PLANT_ID = "demo-plant"


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _ftc_command() -> list[str]:
    """How to run ``ftc`` in a child process: the same interpreter as this one."""
    return [sys.executable, "-m", "service.cli"]


def wait_until_ready(url: str, process: subprocess.Popen[bytes] | None, timeout_s: float = 120.0) -> None:
    """Poll ``/readyz`` until the controller is ready; fail early when its process exits."""
    import httpx

    deadline = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"the controller exited with code {process.returncode} before it was ready")
        try:
            response = httpx.get(f"{url}/readyz", timeout=2.0)
            if response.status_code == 200:
                return
            last = f"HTTP {response.status_code}: {response.text[:200]}"
        except httpx.HTTPError as exc:
            last = type(exc).__name__
        time.sleep(0.25)
    raise RuntimeError(f"the controller at {url} was not ready after {timeout_s:.0f} s ({last})")


@dataclass(frozen=True)
class RunningController:
    """A controller started by :func:`controller_process`."""

    url: str
    process: subprocess.Popen[bytes]


@contextmanager
def controller_process(
    port: int, env: dict[str, str], log_path: Path, ready_timeout_s: float = 120.0
) -> Iterator[RunningController]:
    """Run ``ftc serve`` on 127.0.0.1:``port`` for the duration of the block; yields it (URL, process).

    Its output goes to ``log_path``. On exit it is asked to stop (SIGINT, as uvicorn expects) and killed
    when it does not within 15 s.
    """
    url = f"http://127.0.0.1:{port}"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [*_ftc_command(), "serve", "--host", "127.0.0.1", "--port", str(port)],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            wait_until_ready(url, process, ready_timeout_s)
            yield RunningController(url, process)
        finally:
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


def _library_missing(url: str, faults: tuple[int, ...]) -> list[int]:
    """Catalogue indices among ``faults`` that have no active policy in the library yet."""
    from library_store.store import LibraryStore
    from simulator.faults import CATALOGUE

    with LibraryStore.open(url) as store:
        missing = []
        for index in faults:
            if store.find_policy_for_fault(CATALOGUE[index].key) is None:
                missing.append(index)
        return missing


def _start_on_nominal(database_url: str, plant_id: str) -> None:
    """Make the nominal policy the demo plant's active policy again, so that every run tells the same
    story from a nominal flight (the controller resumes a known plant with whatever it last consolidated).
    """
    from library_store.store import LibraryStore
    from simulator.faults import NOMINAL

    with LibraryStore.open(database_url) as store:
        nominal = store.find_policy_for_fault(NOMINAL.key)
        if nominal is not None:
            store.set_active_policy(plant_id, nominal.id)


def _describe_events(scenario: Any) -> str:
    parts = []
    for event in scenario.events:
        fault = event.resolved_fault()
        when = (
            f"at step {event.step}"
            if event.step is not None
            else f"from the start of episode {event.episode}"
        )
        delay = event.diagnosis_delay()
        told = "never diagnosed" if delay is None else f"diagnosed {delay} steps later"
        parts.append(f"{fault.describe()} ({fault.name}) {when}, {told}")
    return "; ".join(parts) or "no faults"


def _format_reward(value: float | None) -> str:
    return "   n/a" if value is None else f"{value:6.3f}"


def register(app: typer.Typer) -> None:
    """Add the ``demo`` command to the ``ftc`` app."""

    @app.command("demo")
    def demo(
        scenario_file: Path = typer.Option(DEFAULT_SCENARIO, "--scenario", help="Scenario to fly."),
        train_steps: int = typer.Option(DEMO_TRAIN_STEPS, min=1000, help="PPO steps per library policy."),
        finetune_steps: int = typer.Option(DEMO_FINETUNE_STEPS, min=0, help="Online fine-tuning budget."),
        buffer_steps: int = typer.Option(
            DEMO_BUFFER_STEPS, min=1, help="Transitions buffered after the fault."
        ),
        workers: int = typer.Option(2, min=1, help="Training processes."),
        out_dir: Path = typer.Option(
            None, help="Where the telemetry and figure go (default <data dir>/demo)."
        ),
        keep: bool = typer.Option(
            False, "--keep",
            help="Leave the controller and its dashboard running after the story (Ctrl-C stops it).",
        ),
        port: int = typer.Option(0, min=0, max=65535, help="The controller's port (0: a free one)."),
    ) -> None:
        """Train a small library (once), start the controller, fly a leak scenario and tell the story."""
        from service.settings import Settings
        from simulator.runner import RunnerConfig, phase_summary, run_plants
        from simulator.scenario import ScenarioError, load_scenario
        from simulator.telemetry import TelemetryWriter, plot_run

        started = time.monotonic()
        settings = Settings()
        data_dir = Path(settings.data_dir)
        data_dir.mkdir(parents=True, exist_ok=True)
        out_dir = out_dir or data_dir / "demo"
        out_dir.mkdir(parents=True, exist_ok=True)
        if not scenario_file.exists() and not scenario_file.is_absolute():
            shipped = Path(__file__).resolve().parents[2] / scenario_file  # run from outside the checkout
            scenario_file = shipped if shipped.exists() else scenario_file
        try:
            scenario = load_scenario(scenario_file)
        except ScenarioError as exc:
            typer.echo(f"ftc demo: {exc}", err=True)
            raise typer.Exit(code=2) from None

        # 1. the library's database, at the schema head
        from library_store.migrate import upgrade

        database_url = settings.resolved_database_url()
        typer.echo(f"[1/5] library database: {database_url}")
        upgrade(database_url)

        # 2. a small library, trained once
        missing = _library_missing(database_url, DEMO_LIBRARY_FAULTS)
        if missing:
            typer.echo(f"[2/5] training the demo library: faults {missing}, {train_steps} PPO steps each")
            command = [
                *_ftc_command(),
                "train",
                "--faults",
                ",".join(map(str, missing)),
                "--steps",
                str(train_steps),
                "--workers",
                str(workers),
            ]
            training = subprocess.run(command, env={**os.environ}, check=False)
            if training.returncode != 0:
                typer.echo(f"ftc demo: training failed (exit code {training.returncode})", err=True)
                raise typer.Exit(code=1)
        else:
            typer.echo("[2/5] demo library already trained (delete the data directory to train again)")

        _start_on_nominal(database_url, DEMO_PLANT_ID)

        # 3. the controller, with a generated key and a demo-sized fine-tuning budget; a controller that
        # stays up (--keep) uses the data directory's key, so that the operator can find it
        key_place = ""
        if keep:
            from service.api.auth import ApiKeyFileError, key_file_path, resolve_api_key

            try:
                api_key = resolve_api_key(settings)
            except ApiKeyFileError as exc:
                typer.echo(f"ftc demo: {exc}", err=True)
                raise typer.Exit(code=2) from None
            key_place = "FTC_API_KEY" if settings.api_key else f"the file {key_file_path(settings).resolve()}"
        else:
            api_key = secrets.token_urlsafe(24)
        env = {
            **os.environ,
            "FTC_API_KEY": api_key,
            "FTC_DATA_DIR": str(data_dir),
            "FTC_DATABASE_URL": database_url,
            "FTC_FINETUNE_STEPS": str(finetune_steps),
            "FTC_BUFFER_STEPS": str(buffer_steps),
            "FTC_LOG_LEVEL": "WARNING",
        }
        port = port or _free_port()
        typer.echo(f"[3/5] starting the controller on 127.0.0.1:{port} (log: {out_dir / 'controller.log'})")
        with ExitStack() as running:
            controller = running.enter_context(controller_process(port, env, out_dir / "controller.log"))
            url = controller.url
            # 4. the flight
            typer.echo(f"[4/5] flying scenario {scenario.name!r}: {_describe_events(scenario)}")
            config = RunnerConfig(controller_url=url, api_key=api_key, deadline_s=10.0)
            progress = _Progress()
            telemetry_path = out_dir / f"{scenario.name}.csv"
            with TelemetryWriter(telemetry_path) as telemetry:
                (result,) = run_plants(
                    scenario, [DEMO_PLANT_ID], config, telemetry=telemetry, on_step=progress.update
                )
            progress.close()
            adaptation = _adaptation(url, api_key, result.adaptation_ids)
            kept = running.pop_all() if keep else ExitStack()  # --keep: the controller outlives the block

        # 5. the story
        figure = plot_run(result.records, out_dir / f"{scenario.name}.png", title=scenario.name)
        typer.echo("[5/5] the story")
        _tell(result, adaptation, phase_summary(result))
        typer.echo(f"telemetry: {telemetry_path}")
        typer.echo(f"figure:    {figure}")
        typer.echo(f"demo finished in {time.monotonic() - started:.0f} s")
        with kept:
            if keep:
                _keep_serving(controller, key_place)


def _keep_serving(controller: RunningController, key_place: str) -> None:
    """Say where the dashboard and the key are, then wait until the controller stops or Ctrl-C."""
    typer.echo(f"the controller keeps running: dashboard {controller.url}/ui")
    typer.echo(f"  API key: {key_place} (the page asks for it once); Ctrl-C stops the controller")
    try:
        code = controller.process.wait()
    except KeyboardInterrupt:
        typer.echo("stopping the controller")
        return
    typer.echo(f"the controller exited with code {code}", err=True)


class _Progress:
    """A tqdm bar over plant steps that shows the controller's mode."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(unit="step", desc="flight", dynamic_ncols=True)
        self.mode = ""

    def update(self, record: Any) -> None:
        self.bar.update(1)
        if record.mode != self.mode:
            self.mode = record.mode
            self.bar.set_postfix_str(f"mode={record.mode} policy={record.policy_id}")

    def close(self) -> None:
        self.bar.close()


def _adaptation(url: str, api_key: str, adaptation_ids: list[int]) -> dict[str, Any] | None:
    from simulator.runner import ControllerClient

    if not adaptation_ids:
        return None
    client = ControllerClient(url, api_key, timeout_s=10.0)
    try:
        return client.adaptation(adaptation_ids[-1])
    finally:
        client.close()


def _describe_fault(spec: Any) -> str:
    """A fault description in words (``leak 0.005 m^3/s in tank 0``), or the spec as given."""
    from simulator.faults import FaultSpecError, parse_fault

    try:
        return parse_fault(spec).describe()
    except (FaultSpecError, TypeError, ValueError):
        return str(spec)


def _sortable(score: float | None) -> float:
    return float("-inf") if score is None else float(score)


def _score_text(score: float | None) -> str:
    return "n/a" if score is None else f"{score:.4g}"


def _tell(result: Any, adaptation: dict[str, Any] | None, phases: dict[str, Any]) -> None:
    """Print what happened: the fault, the ranking, the choice, and the reward in each phase."""
    if result.fault_steps:
        diagnosis = result.diagnosis_steps[0] if result.diagnosis_steps else "-"
        typer.echo(f"  fault injected at step {result.fault_steps[0]}, diagnosis sent at step {diagnosis}")
    if adaptation is None:
        typer.echo("  no adaptation happened")
    else:
        typer.echo(
            f"  adaptation {adaptation['id']}: {adaptation['status']}, scorer {adaptation.get('scorer')}"
        )
        diagnosis = (adaptation.get("progress") or {}).get("diagnosis")
        if diagnosis is not None:
            typer.echo(f"  diagnosis: {_describe_fault(diagnosis)}")
        identified = format_identification_line(adaptation.get("identification"))
        if identified is not None:
            typer.echo(f"  from the buffer: {identified}")
        scores = adaptation.get("scores") or []
        if adaptation.get("scorer") == "exact-match":
            typer.echo(
                "  the library already holds a policy for exactly this fault (consolidated by an earlier"
                " run): it flew at once and was fine-tuned, its first transitions identified, no ranking"
            )
        if scores:
            typer.echo("  candidates, best first:")
            ranked = sorted(scores, key=lambda entry: -_sortable(entry.get("score")))
            for entry in ranked:
                chosen = "  <- chosen" if entry.get("policy_id") == adaptation.get("chosen_policy_id") else ""
                typer.echo(
                    f"    policy {entry.get('policy_id')!s:>4}  {entry.get('name', '')!s:<24}"
                    f" score {_score_text(entry.get('score'))}{chosen}"
                )
        progress = adaptation.get("progress") or {}
        typer.echo(
            f"  chosen policy {adaptation.get('chosen_policy_id')}, fine-tuned for "
            f"{progress.get('steps', '?')} steps ({progress.get('updates', '?')} PPO updates), "
            f"consolidated as policy {adaptation.get('resulting_policy_id')}"
        )
    typer.echo("  reward, over whole episodes:            episodes  mean return  mean reward/step")
    labels = {
        "before fault": "before the fault",
        "right after fault": "right after it (until adapted)",
        "after adaptation": "after the adaptation",
    }
    for phase, label in labels.items():
        part = phases[phase]
        typer.echo(
            f"    {label:<36} {part.episodes:>8}  {_format_reward(part.mean_return):>11}"
            f"  {_format_reward(part.mean_reward):>16}"
        )
    typer.echo(
        f"  {result.steps} steps, {len(result.episodes)} episodes, {result.fallback_steps} on the fallback;"
        f" policies in control: {_policies_in_control(result)}"
    )


def _policies_in_control(result: Any) -> str:
    """The sequence of policy ids that answered, in order (e.g. ``1 -> 7``)."""
    sequence: list[str] = []
    for record in result.records:
        if record.policy_id is not None and (not sequence or sequence[-1] != str(record.policy_id)):
            sequence.append(str(record.policy_id))
    return " -> ".join(sequence) or "-"
