"""``ftc experiment``: the paper's evaluation (tables 2 and 3, figures 4 and 5) with intervals.

``ftc experiment single-mode|novel|all|composite|mismatch|custom`` computes what is missing of the
F-matrix (cached under ``OUT/cache``, so an interrupted or extended run picks up where it stopped), scores
the buffers, flies issue 13's twin pipelines (``--methods``), and writes ``OUT/report.md``,
``OUT/results.json`` and ``OUT/figures/``.
"""

from __future__ import annotations

import inspect
import logging
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from service.settings import BUFFER_STEPS, FINETUNE_BUDGET, FINETUNE_CHECK_EVERY
from service.vocabulary import DEFAULT_COHORT_SIZE, Engine

app = typer.Typer(no_args_is_help=True, help="Reproduce the paper's experiments (tables 2/3, figures 4/5).")

logger = logging.getLogger(__name__)

SeedsOpt = Annotated[int, typer.Option("--seeds", min=1, help="Seeds per (target, method), paired.")]
StepsOpt = Annotated[
    int, typer.Option("--steps", min=2, help="Step budget from fault onset (buffer included).")
]
ScorersOpt = Annotated[str, typer.Option("--scorers", help="Comma-separated scorer names.")]
WorkersOpt = Annotated[int, typer.Option("--workers", min=1, help="Local worker processes.")]
RayOpt = Annotated[
    str | None,
    typer.Option("--ray-address", help="Ray cluster address, or 'local' for a fresh local instance."),
]
OutOpt = Annotated[Path, typer.Option("--out", help="Directory for the cache, report, figures and JSON.")]
CategoriesOpt = Annotated[
    str, typer.Option("--categories", help="Comma-separated fault categories (targets and novel libraries).")
]
TargetsOpt = Annotated[
    str | None, typer.Option("--targets", help="Comma-separated target faults (a reduced run); default all.")
]
BufferOpt = Annotated[int, typer.Option("--buffer-steps", min=1, help="N: buffered steps before ranking.")]
DatabaseOpt = Annotated[
    str | None, typer.Option("--database-url", help="Library database (default: settings).")
]
TrainMissingOpt = Annotated[
    int,
    typer.Option(
        "--train-missing",
        min=0,
        help="Train policies the library lacks for this many steps (kept under OUT/library, not stored).",
    ),
]
PlantsOpt = Annotated[
    int,
    typer.Option("--plants", min=0, max=1, help="Kept for old command lines: one plant per run (0 or 1)."),
]
HorizonOpt = Annotated[int, typer.Option("--mpc-horizon", min=1, help="MPC look-ahead in steps.")]
EngineOpt = Annotated[
    Engine,
    typer.Option(help="Learning runs: 'cohort' (many at once) or 'sb3' (one learn() each)."),
]
CohortOpt = Annotated[int, typer.Option("--cohort-size", min=1, help="Runs per cohort (cohort engine).")]
ProgressOpt = Annotated[bool, typer.Option("--progress/--no-progress", help="Show progress bars.")]
MethodsOpt = Annotated[
    str,
    typer.Option("--methods", help="Comma-separated twin pipelines flown as rows (mpc-twin, "
                 "twin-norehearsal, twin, twin-noexplore); '' for none."),
]
RehearsalOpt = Annotated[
    int, typer.Option("--rehearsal-steps", min=0, help="Most PPO twin steps of the Twin rehearsal.")
]
RateOpt = Annotated[
    float,
    typer.Option("--twin-rate", min=1.0, help="Twin steps per live second: converts rehearsal compute into "
                 "interim live steps (fixed, so results do not depend on the machine)."),
]
MarginOpt = Annotated[
    float, typer.Option("--gate-margin", min=0.0, max=0.99, help="The gate prefers a PPO policy within this "
                        "share of the best rule's twin return.")
]
EvidenceOpt = Annotated[
    float, typer.Option("--gate-evidence", min=0.0, max=10.0, help="Standard errors of the start-by-start "
                        "difference of twin returns a PPO policy's lead over the best rule must survive at "
                        "the gate (0: the lead alone, the gate before 2026-12-25).")
]
LiveMonitorOpt = Annotated[
    bool, typer.Option("--live-monitor/--no-live-monitor", help="Model the controller's live monitor of a "
                       "controller flying unchanged on a trusted twin (a rule; a policy without live "
                       "exploration): M episodes clearly below the twin's prediction roll back to the gate's "
                       "fallback (off: the runs before 2026-12-25).")
]
FinetuneCheckOpt = Annotated[
    int, typer.Option("--finetune-check-every", min=0, help="Model the controller's fine-tuning check: "
                      "every this many live steps a policy fine-tuned live on a trusted twin is put to its "
                      "gate again, and a rule whose lead over it (less the gate's paired standard errors) "
                      "is now beyond the margin flies the rest of the "
                      "budget (FTC_FINETUNE_CHECK_EVERY's default; 0: off, the runs before 2026-12-25).")
]
GatePolicyActionsOpt = Annotated[
    str, typer.Option("--gate-policy-actions", help="How the gate scores a PPO policy: 'as-flown' (sampled "
                      "where it is fine-tuned live, deterministic for Twin (no exploration)), "
                      "'deterministic' (the gate before 2026-12-20) or 'sampled'.")
]
GateObjectiveOpt = Annotated[
    str, typer.Option("--gate-objective", help="What the gate's twin roll-outs measure: 'rate' (reward per "
                      "step, times the horizon: what a live plant restarting after an early end earns) or "
                      "'return' (the episode return: the gate before 2026-12-20).")
]
CompositeOpt = Annotated[
    int, typer.Option("--composite-targets", min=1, help="Random composite targets of the composite split.")
]
TargetsFileOpt = Annotated[
    Path, typer.Option("--targets-file", help="A JSON list of fault descriptions (the custom targets).")
]
MethodSeedsOpt = Annotated[
    int | None,
    typer.Option("--method-seeds", min=1, help="Fly the twin pipelines on the first N seeds only (a reduced "
                 "run); default: every seed."),
]
SensorNoiseOpt = Annotated[
    float,
    typer.Option("--sensor-noise", min=0.0, max=0.1, help="Standard deviation (m) of the level sensors in "
                 "every run (the policies, rules and buffers see the readings, the rewards are the true "
                 "levels'; the twin pipelines' identification assumes it); 0: noise-free."),
]
DEFAULT_METHODS = "mpc-twin,twin-norehearsal,twin,twin-noexplore"


def _split_list(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _fail(message: str) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def _policies(names: list[str], database_url: str | None, out: Path, train_steps: int, progress: bool):
    """The named policies from the library; missing ones trained (when asked) and cached under OUT."""
    from service.experiments import PolicySet
    from simulator.faults import parse_fault

    zips: dict[str, bytes] = {}
    ids: dict[str, int | None] = {}
    missing = list(names)
    try:
        from library_store.store import LibraryStore
        from service.settings import get_settings

        store = LibraryStore.open(database_url or get_settings().resolved_database_url())
        for name in names:
            record = store.find_policy_for_fault(parse_fault(name).key)
            if record is not None:
                zips[name] = store.load_artifact(record.id)
                ids[name] = record.id
        missing = [n for n in names if n not in zips]
    except Exception as exc:  # no database, or a schema not at head: fall back to training if allowed
        if not train_steps:
            _fail(f"cannot read the policy library ({exc}); run `ftc db upgrade` and `ftc train`, "
                  "or pass --train-missing STEPS")
        logger.warning("library unavailable (%s); training every policy", exc)
    if missing and not train_steps:
        _fail(f"the library has no policy for {', '.join(missing)}; run `ftc train` first "
              "or pass --train-missing STEPS")
    if missing:
        from service.rl.training import train_policy

        directory = out / "library"
        directory.mkdir(parents=True, exist_ok=True)
        for name in missing:
            path = directory / f"{name}__{train_steps}.zip"
            if not path.exists():
                typer.echo(f"training {name} for {train_steps:,} steps (not in the library)")
                model, _ = train_policy(name, steps=train_steps, seed=0)
                tmp = path.with_suffix(".tmp.zip")
                model.save(tmp)
                tmp.replace(path)
            zips[name] = path.read_bytes()
            ids[name] = None
    return PolicySet(zips={n: zips[n] for n in names}, ids=ids)


def _run(
    splits: tuple[str, ...],
    seeds: int,
    steps: int,
    scorers: str,
    workers: int,
    ray_address: str | None,
    out: Path,
    categories: str,
    targets: str | None,
    buffer_steps: int,
    database_url: str | None,
    train_missing: int,
    mpc_horizon: int,
    plants: int,
    progress: bool,
    engine: Engine = Engine.COHORT,
    cohort_size: int = DEFAULT_COHORT_SIZE,
    methods: str = "",
    rehearsal_steps: int = 5_000,
    twin_rate: float = 500.0,
    gate_margin: float = 0.005,
    gate_policy_actions: str = "as-flown",
    gate_objective: str = "rate",
    gate_evidence: float = 1.0,
    live_monitor: bool = True,
    finetune_check_every: int = FINETUNE_CHECK_EVERY,
    composite: tuple[str, ...] | None = None,
    custom: tuple[str, ...] | None = None,
    method_seeds: int | None = None,
    sensor_noise: float = 0.0,
) -> None:
    from service.experiments import ExperimentConfig, ExperimentPlan, run_experiment, write_report
    from service.experiments.pipeline import needed_policies
    from service.reuse.scorers import SCORERS

    scorer_names = _split_list(scorers)
    unknown = [s for s in scorer_names if s not in SCORERS]
    if unknown or not scorer_names:
        given = ", ".join(unknown) or "(none given)"
        _fail(f"unknown scorer(s) {given}; known: {', '.join(sorted(SCORERS))}")
    try:
        config = ExperimentConfig(budget=steps, buffer_steps=buffer_steps, mpc_horizon=mpc_horizon,
                                  plants=plants, engine=engine.value, rehearsal_steps=rehearsal_steps,
                                  twin_rate=twin_rate, gate_margin=gate_margin, sensor_noise=sensor_noise,
                                  gate_policy_actions=gate_policy_actions, gate_objective=gate_objective,
                                  gate_evidence=gate_evidence, live_monitor=live_monitor,
                                  finetune_check_every=finetune_check_every)
        plan = ExperimentPlan(
            splits=splits,
            seeds=tuple(range(seeds)),
            scorers=scorer_names,
            categories=_split_list(categories),
            targets=_split_list(targets) if targets else None,
            config=config,
            methods=_split_list(methods),
            composite=composite,
            custom=custom,
            method_seeds=None if method_seeds is None else tuple(range(min(method_seeds, seeds))),
        )
        trials = plan.trials()
    except ValueError as exc:
        _fail(str(exc))
    if not trials:
        _fail("no trials: check --categories and --targets")
    policies = _policies(needed_policies(trials), database_url, out, train_missing, progress)
    command = "ftc experiment " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    result = run_experiment(plan, policies, out, workers=workers, ray_address=ray_address,
                            progress=progress, command=command, cohort_size=cohort_size)
    paths = write_report(result, out)
    typer.echo(f"report: {paths['report']}")
    typer.echo(f"raw results: {paths['results']}")
    typer.echo(f"wall time {result.wall_seconds:.0f} s with {workers} worker(s); "
               f"{int(result.timing['computed'])} of {int(result.timing['runs'])} runs computed now")


#: Every experiment command's options: (name, annotated type, default). The splits over the paper's
#: catalogue add ``--categories`` and ``--targets``; composite and custom add their own target option.
_OPTIONS: tuple[tuple[str, object, object], ...] = (
    ("seeds", SeedsOpt, 5),
    ("steps", StepsOpt, FINETUNE_BUDGET),
    ("scorers", ScorersOpt, "seed-critic,seed-return,importance,twin"),
    ("workers", WorkersOpt, 2),
    ("ray_address", RayOpt, None),
    ("out", OutOpt, Path("results")),
    ("buffer_steps", BufferOpt, BUFFER_STEPS),
    ("database_url", DatabaseOpt, None),
    ("train_missing", TrainMissingOpt, 0),
    ("mpc_horizon", HorizonOpt, 10),
    ("plants", PlantsOpt, 0),
    ("progress", ProgressOpt, True),
    ("engine", EngineOpt, Engine.COHORT),
    ("cohort_size", CohortOpt, DEFAULT_COHORT_SIZE),
    ("methods", MethodsOpt, DEFAULT_METHODS),
    ("rehearsal_steps", RehearsalOpt, 5_000),
    ("twin_rate", RateOpt, 500.0),
    ("gate_margin", MarginOpt, 0.005),
    ("gate_policy_actions", GatePolicyActionsOpt, "as-flown"),
    ("gate_objective", GateObjectiveOpt, "rate"),
    ("gate_evidence", EvidenceOpt, 1.0),
    ("live_monitor", LiveMonitorOpt, True),
    ("finetune_check_every", FinetuneCheckOpt, FINETUNE_CHECK_EVERY),
    ("method_seeds", MethodSeedsOpt, None),
    ("sensor_noise", SensorNoiseOpt, 0.0),
)
ALL_CATEGORIES = "valves25,valves50,leaks,pumps"
_CATALOGUE_OPTIONS: tuple[tuple[str, object, object], ...] = (
    ("categories", CategoriesOpt, ALL_CATEGORIES),
    ("targets", TargetsOpt, None),
)


def _parameters(options: tuple[tuple[str, object, object], ...]) -> list[inspect.Parameter]:
    return [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=annotation, default=default)
            for name, annotation, default in options]


def _command(splits: tuple[str, ...], target_option: tuple[str, object, object] | None = None,
             targets_of: Callable[[object], dict[str, tuple[str, ...]]] | None = None) -> Callable[..., None]:
    """One ``ftc experiment`` command over ``splits``, taking every option of :data:`_OPTIONS`.

    Without ``target_option`` the command also takes ``--categories`` and ``--targets`` (the paper's
    splits); with it (composite, custom) it takes that option instead, and ``targets_of`` turns its value
    into ``_run``'s ``composite=`` or ``custom=`` targets over the whole catalogue. The signature is built
    once here, so that every command has the same options with the same help and defaults.
    """

    def command(**options: Any) -> None:
        if target_option is not None and targets_of is not None:
            options.update(targets_of(options.pop(target_option[0])), categories=ALL_CATEGORIES,
                           targets=None)
        _run(splits, **options)

    extra = [target_option] if target_option is not None else list(_CATALOGUE_OPTIONS)
    command.__signature__ = inspect.Signature(_parameters((*extra, *_OPTIONS)))  # type: ignore[attr-defined]
    return command


def _composite_targets(count: object) -> dict[str, tuple[str, ...]]:
    from service.experiments.protocol import composite_targets

    return {"composite": tuple(composite_targets(int(str(count))))}


def _custom_targets(path: object) -> dict[str, tuple[str, ...]]:
    from service.experiments.protocol import custom_targets

    try:
        return {"custom": tuple(custom_targets(Path(str(path))))}
    except ValueError as exc:
        _fail(str(exc))


app.command("single-mode", help="Leave one fault out within each category (table 2).")(
    _command(("single-mode",))
)
app.command("novel", help="Target category absent from the library (table 3).")(_command(("novel",)))
app.command("all", help="Both splits, sharing one F-matrix.")(_command(("single-mode", "novel")))
app.command("mismatch", help="The novel split with the twin's identification restricted to a family "
            "lacking the target's fault kinds (what happens when the twin is wrong).")(
    _command(("mismatch",))
)
app.command("composite", help="Random composite targets (seeded); the library is the whole catalogue.")(
    _command(("composite",), ("composite_targets", CompositeOpt, 20), _composite_targets)
)
app.command("custom", help="Targets from --targets-file (a JSON list of faults); library = the catalogue.")(
    _command(("custom",), ("targets_file", TargetsFileOpt, inspect.Parameter.empty), _custom_targets)
)
