"""``ftc simulate``: run the plant standalone under a fixed valve rule and print what it earned.

``ftc simulate --fault 9 --episodes 1 --actions closed|open|random [--seed S] [--sensor-noise S]
[--plot out.png] [--telemetry out.csv]`` plays episodes of FuelTanks-v0 and prints one row per episode
(return and the sums of the reward components); ``--plot`` writes the first episode's tank levels and
reward components over time (the paper's fig. 3); ``--telemetry`` writes every step to the same CSV as a
flight against a controller (:mod:`simulator.telemetry`; plant id ``standalone``, mode ``standalone``),
which ``ftc identify`` reads. The standalone part is :func:`run_standalone`.

``ftc simulate --controller URL --plant-id ID --scenario FILE [--transport http|ws] [--realtime F]
[--api-key K] [--telemetry out.csv] [--plot out.png]`` plays the plant against a running controller
(:mod:`simulator.runner`): the scenario's faults and diagnoses happen at their steps, each step's
telemetry goes to the CSV, the figure is drawn at the end, and the return of each episode is printed
before and after the fault. ``--plant-id`` may be given several times (one thread per plant). The key
comes from ``--api-key`` (with a warning: others can read a command line), else ``FTC_API_KEY``, else
``--api-key-file``, else the key file ``ftc serve`` generated in the data
directory. ``--sensor-noise`` there replaces the scenario's ``sensor_noise``.

An option that does nothing is an error (exit code 2), never silence: ``--fault``, ``--episodes``,
``--actions`` and ``--seed`` given with ``--controller`` (the scenario says what happens), and
``--transport``, ``--realtime``, ``--api-key`` and ``--deadline`` given on a standalone run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import gymnasium as gym
import numpy as np
import typer

import simulator  # noqa: F401  (registers FuelTanks-v0)
from simulator.faults import FaultSpecError, parse_fault
from simulator.reward import COMPONENTS
from simulator.telemetry import StepRecord, TelemetryWriter

ACTION_RULES = ("closed", "open", "random")
#: Plant id and mode of a standalone run's telemetry rows.
STANDALONE = "standalone"
#: Options that only a standalone run uses, and only a flight against a controller uses.
STANDALONE_OPTIONS = {"fault": "--fault", "episodes": "--episodes", "actions": "--actions", "seed": "--seed"}
CONTROLLER_OPTIONS = {
    "transport": "--transport",
    "realtime": "--realtime",
    "api_key": "--api-key",
    "api_key_file": "--api-key-file",
    "deadline": "--deadline",
}


@dataclass
class EpisodeSummary:
    """What one standalone episode did."""

    episode: int
    steps: int
    episode_return: float
    component_sums: dict[str, float]
    end: str  # "terminated" (a wing ran dry) or "truncated" (300 steps)
    levels: np.ndarray = field(repr=False)  # (steps + 1, 6), initial levels first, as the sensors read
    valves: np.ndarray = field(repr=False)  # (steps, 6)
    rewards: np.ndarray = field(repr=False)  # (steps,)
    components: dict[str, np.ndarray] = field(repr=False)  # name -> (steps,)
    true_levels: np.ndarray | None = field(default=None, repr=False)  # (steps + 1, 6), without noise


def run_standalone(
    fault: object = 0,
    episodes: int = 1,
    actions: str = "closed",
    seed: int | None = 0,
    sensor_noise: float = 0.0,
    telemetry: TelemetryWriter | None = None,
) -> list[EpisodeSummary]:
    """Play ``episodes`` episodes on ``fault`` with a fixed valve rule; episode k resets with seed + k.

    :param fault: anything :func:`simulator.faults.parse_fault` accepts
    :param actions: ``closed`` (all valves shut), ``open`` (all open) or ``random`` (uniform, seeded)
    :param sensor_noise: standard deviation of the level sensors (m); the levels returned and written are
        the readings, ``true_levels`` the plant's
    :param telemetry: each step goes there as a :class:`~simulator.telemetry.StepRecord` (steps counted
        over the run, plant id and mode ``standalone``)
    :raises ValueError: for an unknown action rule, episode count or noise (FaultSpecError for a bad fault)
    """
    if actions not in ACTION_RULES:
        raise ValueError(f"actions must be one of {', '.join(ACTION_RULES)}, got {actions!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    parsed = parse_fault(fault)
    env = gym.make("FuelTanks-v0", fault=parsed, sensor_noise=sensor_noise)
    rng = np.random.default_rng(seed)
    summaries = []
    run_step = 0
    for episode in range(episodes):
        obs, reset_info = env.reset(seed=None if seed is None else seed + episode)
        levels, true_levels = [obs], [reset_info["true_levels"]]
        valves: list[np.ndarray] = []
        rewards: list[float] = []
        components: dict[str, list[float]] = {name: [] for name in COMPONENTS}
        while True:
            if actions == "closed":
                action = np.zeros(6, dtype=np.int8)
            elif actions == "open":
                action = np.ones(6, dtype=np.int8)
            else:
                action = rng.integers(0, 2, size=6, dtype=np.int8)
            obs, reward, terminated, truncated, info = env.step(action)
            if telemetry is not None:
                t = len(rewards)
                record = _standalone_record(
                    step=run_step,
                    episode=episode,
                    t=t,
                    reset=(levels[0], true_levels[0]) if t == 0 else None,
                    levels=obs,
                    valves=action,
                    reward=float(reward),
                    ended=(bool(terminated), bool(truncated)),
                    info=info,
                    fault_name=parsed.name if parsed.components else "",
                )
                telemetry.write(record)
            run_step += 1
            levels.append(obs)
            true_levels.append(info["true_levels"])
            valves.append(action)
            rewards.append(float(reward))
            for name in COMPONENTS:
                components[name].append(info["components"][name])
            if terminated or truncated:
                break
        arrays = {name: np.array(values) for name, values in components.items()}
        summaries.append(
            EpisodeSummary(
                episode=episode,
                steps=len(rewards),
                episode_return=float(np.sum(rewards)),
                component_sums={name: float(values.sum()) for name, values in arrays.items()},
                end="terminated" if terminated else "truncated",
                levels=np.array(levels),
                valves=np.array(valves),
                rewards=np.array(rewards),
                components=arrays,
                true_levels=np.array(true_levels),
            )
        )
    env.close()
    return summaries


def _standalone_record(
    *,
    step: int,
    episode: int,
    t: int,
    reset: tuple[np.ndarray, np.ndarray] | None,
    levels: np.ndarray,
    valves: np.ndarray,
    reward: float,
    ended: tuple[bool, bool],
    info: dict[str, Any],
    fault_name: str,
) -> StepRecord:
    """The telemetry row of one standalone step; ``reset`` (read and true levels) on an episode's first."""
    terminated, truncated = ended
    return StepRecord(
        plant_id=STANDALONE,
        step=step,
        episode=episode,
        t=t,
        levels=tuple(float(x) for x in levels),
        valves=tuple(int(v) for v in valves),
        reward=reward,
        components={name: float(value) for name, value in info["components"].items()},
        supplied=float(info["supplied"]),
        terminated=terminated,
        truncated=truncated,
        mode=STANDALONE,
        policy_id=None,
        fault=fault_name,
        fault_active=bool(fault_name),
        diagnosed=False,
        fallback=False,
        latency_ms=None,
        true_levels=tuple(float(x) for x in info["true_levels"]),
        reset_levels=None if reset is None else tuple(float(x) for x in reset[0]),
        reset_true_levels=None if reset is None else tuple(float(x) for x in reset[1]),
    )


def format_table(summaries: list[EpisodeSummary]) -> str:
    """The per-episode table ``ftc simulate`` prints."""
    header = ["episode", "steps", "end", "return", *COMPONENTS]
    rows = [
        [
            str(s.episode),
            str(s.steps),
            s.end,
            f"{s.episode_return:.3f}",
            *(f"{s.component_sums[name]:.3f}" for name in COMPONENTS),
        ]
        for s in summaries
    ]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def _parse_fault_option(text: str) -> object:
    return int(text) if text.strip().lstrip("-").isdigit() else text


def _given(ctx: typer.Context, names: dict[str, str]) -> list[str]:
    """The options among ``names`` (parameter -> flag) that the user typed on the command line.

    Compared by name: typer may carry its own copy of click's ``ParameterSource`` enum.
    """
    sources = {name: ctx.get_parameter_source(name) for name in names}
    return [
        flag for name, flag in names.items() if getattr(sources[name], "name", None) == "COMMANDLINE"
    ]


def _applies(flags: list[str]) -> str:
    return "applies" if len(flags) == 1 else "apply"


def simulate(
    ctx: typer.Context,
    fault: Annotated[
        str, typer.Option(help="Catalogue index (0-16), name (e.g. leaks-1) or JSON description.")
    ] = "0",
    episodes: Annotated[int, typer.Option(min=1, help="Number of episodes.")] = 1,
    actions: Annotated[str, typer.Option(help="Valve rule: closed, open or random.")] = "closed",
    seed: Annotated[int, typer.Option(help="Episode k resets with seed + k; random valves use it too.")] = 0,
    plot: Annotated[
        Path | None,
        typer.Option(
            help="Write a PNG of the first episode's levels and reward components (with --controller: "
            "of the whole run, faults and controller modes marked)."
        ),
    ] = None,
    controller: Annotated[
        str | None, typer.Option(help="Play against the controller at this URL (e.g. http://127.0.0.1:8000).")
    ] = None,
    plant_id: Annotated[
        list[str] | None, typer.Option(help="Plant id at the controller; repeat for several plants.")
    ] = None,
    scenario: Annotated[
        Path | None, typer.Option(help="Scenario file (YAML or JSON): length, seed, faults and diagnoses.")
    ] = None,
    transport: Annotated[
        str, typer.Option(help="http (keep-alive POSTs) or ws (WebSocket stream).")
    ] = "http",
    realtime: Annotated[
        float | None,
        typer.Option(min=0.0, help="Pace: 1 = one step per simulated second, 0 = as fast as answered."),
    ] = None,
    api_key: Annotated[
        str | None,
        typer.Option(
            envvar="FTC_API_KEY", show_envvar=True,
            help="The controller's API key (on the command line other users can see it: prefer FTC_API_KEY "
            "or --api-key-file).",
        ),
    ] = None,
    api_key_file: Annotated[
        Path | None, typer.Option(help="A file holding the controller's API key (e.g. the server's api_key).")
    ] = None,
    telemetry: Annotated[
        Path | None,
        typer.Option(help="Write every step to this CSV file (standalone too; `ftc identify` reads it)."),
    ] = None,
    deadline: Annotated[
        float, typer.Option(min=0.01, help="Seconds a step waits for the controller before the fallback.")
    ] = 2.0,
    sensor_noise: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            help="Std of the level sensors (m); default 0, or with --controller the scenario's sensor_noise.",
        ),
    ] = None,
) -> None:
    """Run the plant standalone, or against a controller with --controller and a scenario."""
    if controller is not None or scenario is not None or plant_id:
        ignored = _given(ctx, STANDALONE_OPTIONS)
        if ignored:
            typer.echo(
                f"error: {', '.join(ignored)} {_applies(ignored)} to a standalone run only; with "
                "--controller the scenario says what happens",
                err=True,
            )
            raise typer.Exit(2)
        if _given(ctx, {"api_key": "--api-key"}):
            typer.echo(
                "warning: a key given with --api-key is visible to other users of this machine (ps); use "
                "FTC_API_KEY or --api-key-file",
                err=True,
            )
        try:
            key = _resolve_api_key(api_key, api_key_file)
        except OSError as exc:
            typer.echo(f"error: --api-key-file: {exc}", err=True)
            raise typer.Exit(2) from None
        _run_with_controller(
            controller, plant_id or [], scenario, transport, realtime, key, telemetry, plot, deadline,
            sensor_noise,
        )
        return
    ignored = _given(ctx, CONTROLLER_OPTIONS)
    if ignored:
        typer.echo(f"error: {', '.join(ignored)} {_applies(ignored)} with --controller only", err=True)
        raise typer.Exit(2)
    noise = 0.0 if sensor_noise is None else sensor_noise
    writer = TelemetryWriter(telemetry) if telemetry is not None else None
    try:
        fault_obj = parse_fault(_parse_fault_option(fault))
        summaries = run_standalone(fault_obj, episodes, actions, seed, noise, telemetry=writer)
    except FaultSpecError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    finally:
        if writer is not None:
            writer.close()
    noise_text = f"; sensor noise {noise:g} m" if noise else ""
    typer.echo(f"fault {fault_obj.name}: {fault_obj.describe()}; valves {actions}; seed {seed}{noise_text}")
    typer.echo(format_table(summaries))
    if telemetry is not None:
        typer.echo(f"telemetry written to {telemetry}")
    if plot is not None:
        from simulator.render import plot_episode

        first = summaries[0]
        path = plot_episode(
            first.levels, first.components, first.rewards, plot,
            title=f"FuelTanks-v0, fault {fault_obj.name} ({fault_obj.describe()}), valves {actions}",
            valves=first.valves,
        )
        typer.echo(f"figure written to {path}")


def _resolve_api_key(api_key: str | None, api_key_file: Path | None = None) -> str | None:
    """``--api-key`` / ``FTC_API_KEY``, else ``--api-key-file``, else the key ``ftc serve`` generated in the
    data directory. Raises OSError when ``api_key_file`` cannot be read or is empty."""
    if api_key:
        return api_key
    if api_key_file is not None:
        key = api_key_file.read_text(encoding="ascii").strip()
        if not key:
            raise OSError(f"{api_key_file} is empty")
        return key
    from service.api.auth import key_file_path
    from service.settings import Settings

    path = key_file_path(Settings())
    if path.is_file():
        return path.read_text(encoding="ascii").strip() or None
    return None


def _run_with_controller(
    controller: str | None,
    plant_ids: list[str],
    scenario_path: Path | None,
    transport: str,
    realtime: float | None,
    api_key: str | None,
    telemetry_path: Path | None,
    plot_path: Path | None,
    deadline: float,
    sensor_noise: float | None = None,
) -> None:
    """The controller-driven mode: play the scenario, write telemetry and figure, print the summary."""
    from simulator.runner import ControllerRejectedError, RunnerConfig, RunnerError, run_plants
    from simulator.scenario import ScenarioError, load_scenario
    from simulator.telemetry import TelemetryWriter, plot_run

    missing = [
        name
        for name, value in (("--controller", controller), ("--scenario", scenario_path))
        if value is None
    ]
    if missing:
        typer.echo(f"error: playing against a controller needs {' and '.join(missing)}", err=True)
        raise typer.Exit(2)
    assert controller is not None and scenario_path is not None
    try:
        plan = load_scenario(scenario_path)
    except ScenarioError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if sensor_noise is not None:
        plan = plan.model_copy(update={"sensor_noise": sensor_noise})
    plants = plant_ids or plan.plants
    if not plants:
        typer.echo("error: give --plant-id (or list 'plants' in the scenario)", err=True)
        raise typer.Exit(2)
    pace = realtime if realtime is not None else (plan.realtime or 0.0)
    try:
        config = RunnerConfig(
            controller_url=controller,
            api_key=api_key,
            transport=transport,  # type: ignore[arg-type]  # RunnerConfig checks it
            realtime=pace,
            deadline_s=deadline,
        )
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(
        f"scenario {plan.name}: plants {', '.join(plants)} -> {controller} ({transport}, "
        f"{'as fast as answered' if pace == 0 else f'realtime x{pace:g}'}"
        + (f", sensor noise {plan.sensor_noise:g} m)" if plan.sensor_noise else ")")
    )
    writer = TelemetryWriter(telemetry_path) if telemetry_path is not None else None
    try:
        results = run_plants(plan, list(plants), config, telemetry=writer)
    except ControllerRejectedError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    except (RunnerError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    finally:
        if writer is not None:
            writer.close()
    for result in results:
        typer.echo(format_run_summary(result))
    if telemetry_path is not None:
        typer.echo(f"telemetry written to {telemetry_path}")
    if plot_path is not None:
        records = [record for result in results for record in result.records]
        path = plot_run(records, plot_path, title=plan.name)
        typer.echo(f"figure written to {path}")


def format_identification_line(identification: dict[str, Any] | None) -> str | None:
    """One line on what the controller identified (its adaptation record's ``identification``)."""
    if not identification:
        return None
    if identification.get("error"):
        return f"identification failed: {identification['error']}"
    try:
        fault = parse_fault(identification.get("fault"))
        described = fault.describe()
    except (FaultSpecError, TypeError, ValueError):
        described = str(identification.get("fault"))
    explained = identification.get("explained")
    if explained is None:
        verdicts = ["explained: unknown"]
    else:
        verdicts = ["explained by the fault family" if explained else "NOT explained by the fault family"]
    agrees = identification.get("diagnosis_agrees")
    if agrees is not None:
        verdicts.append("the diagnosis agrees" if agrees else "the data CONTRADICT the diagnosis")
    unidentified = identification.get("unidentified") or []
    if unidentified:
        verdicts.append(f"{len(unidentified)} parameters not excited")
    return f"identified {described} ({'; '.join(verdicts)})"


def format_run_summary(result: Any) -> str:
    """What a controller-driven run of one plant did: each episode's return and where it lies relative
    to the fault, then the whole episodes before the fault, right after it and after the adaptation."""
    from simulator.runner import phase_summary

    lines = [
        f"plant {result.plant_id}: {result.steps} steps, {len(result.episodes)} episodes, "
        f"{result.fallback_steps} fallback steps, {result.reconnects} reconnections"
    ]
    if result.fault_steps:
        diagnosis = ", ".join(map(str, result.diagnosis_steps)) or "never"
        done = result.adaptation_done_step
        lines.append(
            f"  fault at step {', '.join(map(str, result.fault_steps))}; diagnosis at step {diagnosis}; "
            f"adaptation {', '.join(map(str, result.adaptation_ids)) or '-'}"
            + (f", finished at step {done}" if done is not None else "")
        )
    for adaptation_id, adaptation in getattr(result, "adaptations", {}).items():
        line = format_identification_line(adaptation.get("identification"))
        if line:
            lines.append(f"  adaptation {adaptation_id}: {line}")
    header = ["episode", "steps", "phase", "return", "fallback", "mode at end"]
    rows = [
        [str(e.episode), str(e.steps), e.phase, f"{e.episode_return:.3f}", str(e.fallback_steps)]
        + [e.final_mode]
        for e in result.episodes
    ]
    if rows:
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
        lines.append("  " + "  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True)))
        lines += ["  " + "  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    for phase, part in phase_summary(result).items():
        if part.episodes:
            lines.append(
                f"  {phase:<17}: {part.episodes} whole episode(s), mean return {part.mean_return:.2f}, "
                f"mean reward per step {part.mean_reward:.4f}"
            )
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    """Add the ``simulate`` command to the ``ftc`` app."""
    app.command("simulate")(simulate)
