"""``ftc demo``: the whole story on one machine, from a fresh clone (what ``make demo`` runs).

1. Set up the data directory (``.ftc`` by default, ``FTC_DATA_DIR``) and bring the embedded SQLite
   library to the schema head (what ``ftc db upgrade`` does).
2. Train a small library when the library lacks it -- the nominal policy and a few catalogue faults, the
   leaks among them -- with ``ftc train`` (progress bars; policies already in the library are kept, so a
   second run starts at once). Policies an earlier demo run consolidated for the scenario's diagnosed
   fault are retired, so that every run ranks again instead of reusing an exact match.
3. Start the controller (``ftc serve``, one uvicorn worker) on a free loopback port with a freshly
   generated API key passed through the environment, with the twin pipeline (``FTC_ADAPTATION=twin``,
   whatever the environment says), a demo-sized rehearsal and a demo-sized budget.
4. Fly the plant on ``scenarios/demo-leak.yaml``: a nominal flight, an abrupt leak, its diagnosis; the
   controller buffers, identifies the fault (the twin), ranks its policies and the rules on the twin,
   rehearses the best policy on the twin while the ranking's best controller flies, gates what flies,
   flies it for the budget (watched by the live monitor) and consolidates the best PPO policy found.
5. Print the story -- the identified fault beside the diagnosis, the twin's ranking, the rehearsal, the
   gate's decision, the fault-to-swap time and the returns before the fault, right after it, after the
   swap and after adaptation -- write the telemetry and the figure (one representative episode per
   phase, :mod:`service.commands.demo_figure`), stop the controller.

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
from simulator.telemetry import FALLBACK_MODE, POLICY_FLYING

#: Catalogue faults the demo library holds besides the nominal policy: two leaks (the demo's fault, a
#: leak in tank 0, is left out so that the controller must rank), a pump and a valve fault.
DEMO_LIBRARY_FAULTS = (0, 10, 11, 13, 5)
DEMO_TRAIN_STEPS = 20_000
#: Steps of the adaptation after the buffer: the interim controller's while the rehearsal runs, then what
#: the gate chose (a rule flies them unchanged; a PPO policy is fine-tuned live).
DEMO_FINETUNE_STEPS = 5_000
DEMO_BUFFER_STEPS = 500
#: The rehearsal on the twin, demo-sized: at most this many PPO steps and wall seconds. The controller kills
#: a rehearsal 30 s past its bound counted from the rehearsal process's start, which takes ~25 s on a
#: loaded 2-core machine, as the MPC imitation before PPO takes ~20 s: 20 s and 30 s timed out under a load
#: of 10. The PPO steps bound keeps a quiet machine's rehearsal (and the interim steps) short.
DEMO_REHEARSAL_STEPS = 3_000
DEMO_REHEARSAL_WALL_S = 60.0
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


def _retire_earlier_results(database_url: str, scenario: Any) -> list[int]:
    """Retire the active policies an earlier run consolidated for the scenario's diagnosed faults (those
    with a parent: adapted, not trained), so that the controller ranks on the twin again rather than
    reusing an exact match; returns their ids. Trained library policies are never retired."""
    from library_store.store import LibraryStore

    diagnosed = (event.diagnosed_fault() for event in scenario.events)
    keys = {fault.key for fault in diagnosed if fault is not None}
    retired: list[int] = []
    with LibraryStore.open(database_url) as store:
        for key in sorted(keys):
            for record in store.list_policies(fault_key=key, status="active"):
                if record.parent_id is not None:
                    store.retire_policy(record.id)
                    retired.append(record.id)
    return retired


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
        finetune_steps: int = typer.Option(
            DEMO_FINETUNE_STEPS, min=0,
            help="Adaptation budget after the buffer (FTC_FINETUNE_STEPS): the interim controller's steps "
            "while the rehearsal runs, then the gated controller's (fine-tuned live when it is a policy).",
        ),
        buffer_steps: int = typer.Option(
            DEMO_BUFFER_STEPS, min=1, help="Transitions buffered after the fault."
        ),
        rehearsal_steps: int = typer.Option(
            DEMO_REHEARSAL_STEPS, min=0,
            help="Most PPO steps of the rehearsal on the twin (FTC_REHEARSAL_STEPS; 0: no rehearsal).",
        ),
        rehearsal_wall_s: float = typer.Option(
            DEMO_REHEARSAL_WALL_S, min=1.0, max=3600.0,
            help="Most wall seconds of the rehearsal on the twin (FTC_REHEARSAL_WALL_S).",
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
        """Train a small library (once), start the controller with the twin pipeline, fly a leak scenario
        and tell the story (the data directory is FTC_DATA_DIR, .ftc by default)."""
        from service.settings import Settings
        from simulator.runner import RunnerConfig, run_plants
        from simulator.scenario import ScenarioError, load_scenario
        from simulator.telemetry import TelemetryWriter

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
        retired = _retire_earlier_results(database_url, scenario)
        if retired:
            typer.echo(
                f"      retired polic{'y' if len(retired) == 1 else 'ies'} {', '.join(map(str, retired))}, "
                "consolidated for the demo's fault by an earlier run, so that the controller ranks again"
            )

        _start_on_nominal(database_url, DEMO_PLANT_ID)

        # 3. the controller, with a generated key, the twin pipeline and demo-sized rehearsal and budget;
        # a controller that stays up (--keep) uses the data directory's key, so that the operator can find it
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
            "FTC_ADAPTATION": "twin",
            "FTC_FINETUNE_STEPS": str(finetune_steps),
            "FTC_BUFFER_STEPS": str(buffer_steps),
            "FTC_REHEARSAL_STEPS": str(rehearsal_steps),
            "FTC_REHEARSAL_WALL_S": str(rehearsal_wall_s),
            "FTC_LOG_LEVEL": "WARNING",
        }
        port = port or _free_port()
        typer.echo(
            f"[3/5] starting the controller on 127.0.0.1:{port}: FTC_ADAPTATION=twin, rehearsal "
            f"{rehearsal_steps} PPO steps / {rehearsal_wall_s:g} s, budget {finetune_steps} steps "
            f"(log: {out_dir / 'controller.log'})"
        )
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
            marks = _marks(url, api_key, DEMO_PLANT_ID)
            kept = running.pop_all() if keep else ExitStack()  # --keep: the controller outlives the block

        # 5. the story
        swap = find_swap(result, adaptation, marks, progress.wall)
        phases = story_phases(result, swap)
        figure = _figure(result, adaptation, phases, swap, out_dir / f"{scenario.name}.png", scenario.name)
        typer.echo("[5/5] the story")
        for line in story_lines(result, adaptation, swap, phases):
            typer.echo(line)
        typer.echo(f"telemetry: {telemetry_path}")
        typer.echo(f"figure:    {figure} (one representative episode per phase)")
        typer.echo(f"demo finished in {time.monotonic() - started:.0f} s")
        with kept:
            if keep:
                _keep_serving(controller, key_place)


def _stop_request(signum: int, frame: Any) -> None:
    """SIGINT or SIGTERM while ``--keep`` waits: stop the controller (as Ctrl-C does)."""
    raise KeyboardInterrupt


def _keep_serving(controller: RunningController, key_place: str) -> None:
    """Say where the dashboard and the key are, then wait until the controller stops, Ctrl-C or SIGTERM.

    Both signals get a handler of their own for the wait: a process started in the background by a
    non-interactive shell (or by a parent that ignores SIGINT) inherits SIGINT ignored, and Python then
    installs no KeyboardInterrupt for it, so Ctrl-C (``kill -INT``) did nothing and the demo hung; SIGTERM,
    a process manager's stop, killed the demo and left its controller running."""
    typer.echo(f"the controller keeps running: dashboard {controller.url}/ui")
    typer.echo(f"  API key: {key_place} (the page asks for it once); Ctrl-C stops the controller")
    previous = {sig: signal.signal(sig, _stop_request) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = controller.process.wait()
    except KeyboardInterrupt:
        typer.echo("stopping the controller")
        return
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    typer.echo(f"the controller exited with code {code}", err=True)


def _flyer(record: Any) -> str:
    """What flew a step for the progress bar: ``policy=3``, ``rule mpc``, or ``a rule flies`` (an older
    controller's step without a policy id, which does not name the rule)."""
    if record.policy_id is not None:
        return f"policy={record.policy_id}"
    rule = _rule_name(record)
    if rule is not None:
        return f"rule {rule}"
    return "a rule flies"


def _rule_name(record: Any) -> str | None:
    """The rule a step's ``flying`` names (None: a policy, the fallback, or not known)."""
    return record.flying if record.flying not in ("", POLICY_FLYING, FALLBACK_MODE) else None


class _Progress:
    """A tqdm bar over plant steps that shows the controller's mode; it also keeps each step's wall time
    (``time.time()`` when the step was done, by run step), for the fault-to-swap time in seconds."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(unit="step", desc="flight", dynamic_ncols=True)
        self.mode: tuple[str, int | None, str] | None = None
        self.wall: dict[int, float] = {}

    def update(self, record: Any) -> None:
        self.wall[record.step] = time.time()
        self.bar.update(1)
        shown = (record.mode, record.policy_id, record.flying)
        if shown != self.mode:
            self.mode = shown
            self.bar.set_postfix_str(f"mode={record.mode} {_flyer(record)}")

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


def _marks(url: str, api_key: str, plant_id: str) -> list[dict[str, Any]]:
    """The plant's telemetry marks (``GET /v1/plants/{id}/history``: diagnosis, mode changes, the interim
    controller, the gate, a rollback), each with the controller's wall time; [] when it cannot say."""
    from simulator.runner import ControllerClient, RunnerError

    client = ControllerClient(url, api_key, timeout_s=10.0)
    try:
        history = client.request("GET", f"/v1/plants/{plant_id}/history", "history", params={"limit": 1})
        return list(history.get("marks") or [])
    except RunnerError:
        return []
    finally:
        client.close()


# ------------------------------------------------------------------------------------------ the story
@dataclass(frozen=True)
class Swap:
    """When what the gate chose started flying, and what led up to it (run steps; None: did not happen).

    ``interim_step``: the first step flown by the ranking's best controller while the rehearsal ran;
    ``gate_step``: the first step after the gate's decision (the plant's mode becomes ``adapting``);
    ``swap_step``: the first step flown by what the gate chose (the interim's, when the gate kept it);
    ``seconds``: wall seconds from the fault's step to ``swap_step`` (the demo's own clock);
    ``stages``: the way there, as (what, first run step, its wall time or None), from the fault on.
    """

    fault_step: int | None
    diagnosis_step: int | None
    interim_step: int | None
    interim: str | None
    gate_step: int | None
    swap_step: int | None
    chosen: str | None
    seconds: float | None
    stages: tuple[tuple[str, int, float | None], ...] = ()

    @property
    def steps(self) -> int | None:
        """Steps from the fault to the swap (one step is one simulated second)."""
        if self.fault_step is None or self.swap_step is None:
            return None
        return self.swap_step - self.fault_step


def _progress(adaptation: dict[str, Any] | None) -> dict[str, Any]:
    return (adaptation or {}).get("progress") or {}


def find_swap(
    result: Any, adaptation: dict[str, Any] | None, marks: list[dict[str, Any]], wall: dict[int, float]
) -> Swap:
    """Locate the swap in the run's records.

    The gate's decision is the first step in mode ``adapting`` after the fault. The interim controller
    (flown while rehearsing) starts at the controller's ``interim`` mark: a rule shows in the records,
    directly when the controller sends ``flying`` (the first step from the ranking on that names it),
    else (an older controller) as ``policy_id`` empty in mode ``ranking``; a policy is found by the mark's
    wall time against the demo's step clock. When the gate kept the interim controller, that is where its
    choice began flying; a rule the gate chose that the records name flies from the first step naming it
    (from the ranking on).
    """
    records = result.records
    fault = result.fault_steps[0] if result.fault_steps else None
    diagnosis = result.diagnosis_steps[0] if result.diagnosis_steps else None
    gate = _progress(adaptation).get("gate") or {}
    interim_gate = gate.get("interim") or (gate if gate.get("stage") != "after rehearsal" else {})
    interim_name = interim_gate.get("choice")
    chosen = gate.get("choice")
    after = [r for r in records if fault is not None and r.step >= fault]
    gate_step = next((r.step for r in after if r.mode == "adapting"), None)
    ranking_step = next((r.step for r in after if r.mode == "ranking"), None)
    ranked = [r for r in after if ranking_step is not None and r.step >= ranking_step]
    interim_step = None
    interim_marks = [m for m in marks if m.get("kind") == "interim"]
    if interim_marks:
        interim_name = interim_marks[-1].get("label") or interim_name
        if (interim_marks[-1].get("detail") or {}).get("kind") == "rule":
            interim_step = next((r.step for r in ranked if r.flying == interim_name), None)
            if interim_step is None:  # an older controller: no flying, a rule's steps have no policy id
                unnamed = (r for r in after if r.mode == "ranking" and r.policy_id is None and not r.flying)
                interim_step = next((r.step for r in unnamed), None)
        else:
            at = float(interim_marks[-1].get("time") or 0.0)
            interim_step = next((r.step for r in after if wall.get(r.step, 0.0) > at), None)
        if gate_step is not None and interim_step is not None and interim_step > gate_step:
            interim_step = None
    else:
        interim_name = None  # no rehearsal: no interim controller
    swap_step = gate_step
    if interim_step is not None and chosen is not None and chosen == interim_name:
        swap_step = interim_step
    elif gate.get("kind") == "rule" and chosen is not None:
        swap_step = next((r.step for r in ranked if r.flying == chosen), gate_step)
    seconds = None
    if fault is not None and swap_step is not None and fault in wall and swap_step in wall:
        seconds = wall[swap_step] - wall[fault]
    stages: list[tuple[str, int]] = []
    if fault is not None:
        stages.append(("fault", fault))
        if diagnosis is not None:
            stages.append(("diagnosis", diagnosis))
        for mode in ("buffering", "identifying", "ranking"):
            first = next((r.step for r in after if r.mode == mode), None)
            if first is not None and (gate_step is None or first < gate_step):
                stages.append((mode, first))
        if interim_step is not None:
            stages.append((f"{interim_name} flies while rehearsing", interim_step))
        if gate_step is not None:
            stages.append(("the gate's choice flies" if swap_step == gate_step else "the gate decides",
                           gate_step))
    timed = tuple((what, step, wall.get(step)) for what, step in sorted(stages, key=lambda item: item[1]))
    return Swap(fault, diagnosis, interim_step, interim_name, gate_step, swap_step, chosen, seconds, timed)


@dataclass(frozen=True)
class Phase:
    """Whole episodes of one phase of the story."""

    label: str
    episodes: list[Any]
    steps: int
    mean_return: float | None
    mean_reward: float | None


STORY_PHASES = ("before the fault", "right after it (until the swap)", "after the swap",
                "after adaptation")


def story_phases(result: Any, swap: Swap) -> dict[str, Phase]:
    """The run's whole episodes in four phases: before the fault; after it until the swap (the extant
    policy buffering, then the interim controller when the gate did not keep it); from the swap until
    the adaptation ended; after it. An episode that straddles a boundary belongs to neither side."""
    fault, swap_step = swap.fault_step, swap.swap_step
    done = result.adaptation_done_step
    groups: dict[str, list[Any]] = {label: [] for label in STORY_PHASES}
    for episode in result.episodes:
        first, last = episode.first_step, episode.last_step
        if fault is None or last < fault:
            groups[STORY_PHASES[0]].append(episode)
        elif swap_step is None or last < swap_step:
            groups[STORY_PHASES[1]].append(episode)
        elif first >= swap_step and (done is None or last < done):
            groups[STORY_PHASES[2]].append(episode)
        elif done is not None and first >= done:
            groups[STORY_PHASES[3]].append(episode)
    rewards = [record.reward for record in result.records]
    phases = {}
    for label, episodes in groups.items():
        steps = sum(e.steps for e in episodes)
        total = sum(sum(rewards[e.first_step : e.last_step + 1]) for e in episodes)
        phases[label] = Phase(
            label, episodes, steps,
            sum(e.episode_return for e in episodes) / len(episodes) if episodes else None,
            total / steps if steps else None,
        )
    return phases


def _describe_fault(spec: Any) -> str:
    """A fault description in words (``leak 0.005 m^3/s in tank 0``), or the spec as given."""
    from simulator.faults import FaultSpecError, parse_fault

    try:
        return parse_fault(spec).describe()
    except (FaultSpecError, TypeError, ValueError):
        return str(spec)


def _num(value: Any, digits: int = 2) -> str:
    return "n/a" if value is None else f"{float(value):.{digits}f}"


def _interval(interval: Any) -> str:
    if not interval or len(interval) != 2 or None in interval:
        return ""
    return f"[{float(interval[0]):.2f}, {float(interval[1]):.2f}]"


def _what(name: Any, kind: Any, policy_id: Any) -> str:
    """``mpc (rule)``, ``nominal (policy 3)``."""
    if kind == "rule":
        return f"{name} (rule)"
    return f"{name} (policy {policy_id})" if policy_id is not None else f"{name} (policy, not stored)"


def ranking_lines(adaptation: dict[str, Any]) -> list[str]:
    """The twin's ranking, best first: every policy and rule with its score and interval, and the gate's
    whole-episode score of each beside it when the gate recorded one."""
    scores = adaptation.get("scores") or []
    if not scores:
        return []
    gate = _progress(adaptation).get("gate") or {}
    scored = (gate.get("interim") or gate).get("candidates") or []
    gate_scores = {c.get("name"): c for c in scored}
    horizon = (gate.get("interim") or gate).get("horizon")
    lines = [
        f"  the twin's ranking (scorer {adaptation.get('scorer')}: the lower bound over posterior samples of "
        "the twin's reward rate, whole episodes from resets), best first:"
    ]
    ranked = sorted(scores, key=lambda e: -(float("-inf") if e.get("score") is None else e["score"]))
    for entry in ranked:
        kind = entry.get("kind", "policy")
        what = _what(entry.get("name"), kind, entry.get("policy_id"))
        text = f"    {what:<26} score {_num(entry.get('score')):>8}"
        text += f"  {_interval(entry.get('interval')):<18}"
        by_gate = gate_scores.get(entry.get("name"))
        if by_gate is not None and by_gate.get("gate_score") is not None:
            text += f"  gate ({horizon} steps) {_num(by_gate['gate_score']):>7}"
            text += f" {_interval(by_gate.get('gate_interval'))}"
        lines.append(text.rstrip())
    return lines


def rehearsal_lines(adaptation: dict[str, Any]) -> list[str]:
    """The rehearsal on the twin: its start, steps, wall time, twin return before/after, what stopped it."""
    rehearsal = _progress(adaptation).get("rehearsal")
    if not rehearsal:
        return ["  rehearsal: none"]
    status = rehearsal.get("status")
    if status != "done":
        reason = rehearsal.get("reason") or rehearsal.get("error") or ""
        return [f"  rehearsal: {status}" + (f" ({reason})" if reason else "")]
    imitation = rehearsal.get("imitation_steps") or 0
    lines = [
        f"  rehearsal on the twin: from {rehearsal.get('start')}, "
        + (f"{imitation} steps imitating MPC, then " if imitation else "")
        + f"{rehearsal.get('steps', 0)} PPO steps ({rehearsal.get('updates', 0)} updates) in "
        f"{_num(rehearsal.get('wall_s'), 1)} s ({_num(rehearsal.get('process_wall_s'), 1)} s with the "
        f"process's start), stopped by {rehearsal.get('stopped_by')}",
        f"    twin return {_num(rehearsal.get('twin_return_before'))} before -> "
        f"{_num(rehearsal.get('twin_return_after'))} after "
        f"({'improved' if rehearsal.get('improved') else 'not improved: the start is kept'}); "
        f"{rehearsal.get('interim_steps', '?')} live steps flew meanwhile",
    ]
    return lines


def gate_lines(adaptation: dict[str, Any]) -> list[str]:
    """The gate's decision: what flies and its score, the best policy and the best rule, the fallback;
    when a rule flies, how far the best PPO policy is behind it on the twin."""
    gate = _progress(adaptation).get("gate")
    if not gate:
        return []
    stage = gate.get("stage") or "on the ranking"
    horizon = gate.get("horizon")
    chosen_score = (gate.get("scores") or {}).get(gate.get("choice"))
    best_policy, best_rule, fallback = gate.get("best_policy"), gate.get("best_rule"), gate.get("fallback")
    if chosen_score is None:
        for entry in (best_policy, best_rule):
            if entry and entry.get("name") == gate.get("choice"):
                chosen_score = entry.get("score")
    what = _what(gate.get("choice"), gate.get("kind"), gate.get("policy_id"))
    evidence = ""
    if gate.get("evidence") and gate.get("paired_se") is not None:
        evidence = (f", its lead less {float(gate['evidence']):g} paired standard error"
                    f" ({_num(gate['paired_se'])}) of the start-by-start difference")
    lines = [
        f"  gate ({stage}; pessimistic twin returns"
        + (f" over {horizon} steps" if horizon else "")
        + f", a policy preferred within {100 * float(gate.get('margin') or 0):.1f} %{evidence}):"
        f" {what} flies, score {_num(chosen_score)}",
        "    best policy "
        + (f"{best_policy.get('name')} {_num(best_policy.get('score'))}" if best_policy else "none")
        + "; best rule "
        + (f"{best_rule.get('name')} {_num(best_rule.get('score'))}" if best_rule else "none")
        + "; fallback "
        + (f"{fallback.get('name')} {_num(fallback.get('score'))}" if fallback else "none"),
    ]
    if gate.get("kind") == "rule":
        rule_name = f"the rule {gate.get('choice')}"
        if gate.get("choice") == "mpc":
            rule_name = "MPC on the identified twin"
        line = f"  the gate chose a rule: {rule_name} flies the plant, not a learned policy"
        if best_policy and best_rule and best_policy.get("score") is not None and best_rule.get("score"):
            behind = float(best_rule["score"]) - float(best_policy["score"])
            share = 100 * behind / abs(float(best_rule["score"]))
            line += (f"; the best PPO policy, {best_policy.get('name')}, is {behind:.2f} ({share:.1f} %)"
                     " behind it on the twin")
        lines.append(line)
    return lines


def swap_lines(swap: Swap) -> list[str]:
    """The fault-to-swap time, in steps (simulated seconds) and wall seconds, and what led up to it."""
    if swap.fault_step is None:
        return []
    lines = []
    if swap.swap_step is None:
        lines.append("  fault to swap: what the gate chose never flew in this run")
    else:
        wall = f", {swap.seconds:.1f} s wall" if swap.seconds is not None else ""
        kept = " (the gate kept the interim controller)" if swap.swap_step != swap.gate_step else ""
        lines.append(
            f"  fault to swap: {swap.steps} steps ({swap.steps} s simulated{wall}) until {swap.chosen} "
            f"flew, from step {swap.swap_step}{kept}"
        )
    parts = []
    for index, (what, step, at) in enumerate(swap.stages):
        if index == 0:
            parts.append(f"{what} {step}")
            continue
        _, before, before_at = swap.stages[index - 1]
        took = f"+{step - before}"
        if at is not None and before_at is not None:
            took += f", {at - before_at:.1f} s"
        parts.append(f"({took}) {what} {step}")
    if len(parts) > 1:
        lines.append("    steps: " + " -> ".join(parts))
        lines.append("    (the flight runs as fast as the controller answers: only the diagnosis delay and "
                     "the buffer are fixed in steps; at 1 step/s the later stages would take about their "
                     "wall seconds in steps)")
    return lines


def monitor_lines(adaptation: dict[str, Any]) -> list[str]:
    """The live monitor's verdict (a controller flying unchanged is watched against the twin)."""
    monitor = _progress(adaptation).get("monitor")
    if not monitor:
        return []
    episodes = monitor.get("episodes") or []
    worse = sum(1 for e in episodes if e.get("clearly_worse"))
    rollback = monitor.get("rollback")
    text = (
        f"  live monitor: predicted return {_num(monitor.get('predicted_return'))}"
        f" for {monitor.get('flying')}; {len(episodes)} episode(s) judged, {worse} clearly worse; "
    )
    if rollback:
        text += f"rolled back from {rollback.get('from')} to {rollback.get('to')}"
    else:
        text += "no rollback"
    return [text]


def finetune_check_lines(adaptation: dict[str, Any]) -> list[str]:
    """The fine-tuning checks of a policy fine-tuned live (``FTC_FINETUNE_CHECK_EVERY``): how many, and
    whether a rule took over."""
    check = _progress(adaptation).get("finetune_check")
    if not check:
        return []
    checks = check.get("checks") or []
    text = (f"  fine-tuning checks: {len(checks)} (every {check.get('every')} live steps) of "
            f"{check.get('policy')}")
    switch = check.get("switch")
    if switch:
        text += (f"; after {switch.get('after_steps')} steps {switch.get('to')} beat it on the twin "
                 f"({_num(switch.get('rule_score'))} against {_num(switch.get('score'))}): it flies from "
                 "then on")
    elif checks:
        last = checks[-1]
        text += (f"; it kept learning (last: {_num(last.get('score'))} against {last.get('rule')}'s "
                 f"{_num(last.get('rule_score'))})")
    return [text]


def twin_learning_lines(adaptation: dict[str, Any]) -> list[str]:
    """The learning rounds on the twin while a rule or a deterministic policy flies
    (``FTC_TWIN_LEARNING_ROUNDS``): each round's twin score against the flying controller's, and whether a
    PPO policy took over."""
    learning = _progress(adaptation).get("twin_learning")
    if not learning:
        return []
    rounds = learning.get("rounds") or []
    flying = learning.get("flying") or learning.get("rule")
    under_rule = learning.get("rule") is not None
    text = (f"  learning on the twin while {flying} flies: {len(rounds)} of "
            f"{learning.get('rounds_planned')} round(s)")
    if rounds:
        text += f" (policy / {'rule' if under_rule else 'flying policy'}: " + ", ".join(
            f"{_num(r.get('twin_score'))} / {_num(r.get('flying_score', r.get('rule_score')))}"
            for r in rounds) + ")"
    took = learning.get("took_over")
    if took:
        text += (f"; {took.get('policy')} took over from {took.get('from')} after round {took.get('round')},"
                 f" {took.get('after_steps')} live steps into the budget")
    else:
        still = "the rule" if under_rule else flying
        text += f"; {still} still flies ({learning.get('stopped_by') or learning.get('status')})"
    return [text]


def story_lines(
    result: Any, adaptation: dict[str, Any] | None, swap: Swap, phases: dict[str, Phase]
) -> list[str]:
    """What happened, as the demo prints it."""
    lines = []
    if adaptation is None:
        lines.append("  no adaptation happened")
    else:
        lines.append(
            f"  adaptation {adaptation['id']}: {adaptation['status']}, scorer {adaptation.get('scorer')}"
        )
        diagnosis = _progress(adaptation).get("diagnosis")
        identified = format_identification_line(adaptation.get("identification"))
        lines.append(f"  diagnosis: {_describe_fault(diagnosis) if diagnosis is not None else 'none'}")
        lines.append(f"  identified from the buffer: {identified or 'nothing (no identification)'}")
        if adaptation.get("scorer") == "exact-match":
            lines.append("  the library already holds a policy for exactly this fault: it flew at once and "
                         "was fine-tuned, its first transitions identified, no ranking")
        lines += ranking_lines(adaptation)
        lines += rehearsal_lines(adaptation)
        lines += gate_lines(adaptation)
        lines += swap_lines(swap)
        lines += twin_learning_lines(adaptation)
        lines += finetune_check_lines(adaptation)
        lines += monitor_lines(adaptation)
        progress = _progress(adaptation)
        resulting = adaptation.get("resulting_policy_id")
        flown = swap.chosen or f"policy {adaptation.get('chosen_policy_id')}"
        text = (f"  adaptation: {progress.get('steps', '?')} steps under {flown} and before it "
                f"({progress.get('updates', 0)} PPO updates on the live plant); ")
        if resulting is not None:
            text += f"consolidated as policy {resulting}, the plant's active policy"
            gate = progress.get("gate") or {}
            if gate.get("kind") == "rule":
                text += f" ({gate.get('choice')} goes on flying until the next fault)"
        else:
            text += "no new policy"
        lines.append(text)
    lines.append("  returns over whole episodes:            episodes  mean return  mean reward/step")
    for label, phase in phases.items():
        lines.append(
            f"    {label:<36} {len(phase.episodes):>8}  {_format_reward(phase.mean_return):>11}"
            f"  {_format_reward(phase.mean_reward):>16}"
        )
    lines.append(
        f"  {result.steps} steps, {len(result.episodes)} episodes, {result.fallback_steps} on the fallback;"
        f" policies in control: {_policies_in_control(result)}"
    )
    return lines


def _policies_in_control(result: Any) -> str:
    """What answered, in order (e.g. ``3 -> rule mpc -> 7``; ``rule`` where the reply named no policy and
    no rule, as an older controller's did)."""
    sequence: list[str] = []
    for record in result.records:
        if record.fallback:
            continue
        rule = _rule_name(record)
        name = str(record.policy_id) if record.policy_id is not None else f"rule {rule}" if rule else "rule"
        if not sequence or sequence[-1] != name:
            sequence.append(name)
    return " -> ".join(sequence) or "-"


def _figure(
    result: Any, adaptation: dict[str, Any] | None, phases: dict[str, Phase], swap: Swap, path: Path,
    title: str,
) -> Path:
    """One representative episode per phase (:mod:`service.commands.demo_figure`)."""
    from service.commands.demo_figure import PhasePanel, plot_phases, representative

    rule = swap.chosen if (_progress(adaptation).get("gate") or {}).get("kind") == "rule" else None
    panels = []
    for label, phase in phases.items():
        episode = representative(phase.episodes)
        flown = _flown_by(result.records, episode, rule) if episode is not None else ""
        panels.append(PhasePanel(label, episode, len(phase.episodes), flown))
    marks = {"fault injected": swap.fault_step, "diagnosis sent": swap.diagnosis_step, "swap": swap.swap_step}
    return plot_phases(result.records, panels, path, title=title, marks=marks)


def _flown_by(records: Any, episode: Any, rule: str | None) -> str:
    """What flew an episode, in order: ``policy 3 (ranking)``, ``mpc (adapting)`` (the rule a step's
    ``flying`` names; a step without a policy id or a name was flown by ``rule``, the gate's rule)."""
    seen: list[str] = []
    for record in records[episode.first_step : episode.last_step + 1]:
        if record.fallback:
            what = "fallback"
        elif record.policy_id is not None:
            what = f"policy {record.policy_id} ({record.mode})"
        else:
            what = f"{_rule_name(record) or rule or 'a rule'} ({record.mode})"
        if not seen or seen[-1] != what:
            seen.append(what)
    return ", then ".join(seen[:3]) + (", ..." if len(seen) > 3 else "")
