"""Runtime settings of the controller, the CLI and the experiments (environment prefix ``FTC_``).

One pydantic-settings class, no default secrets: the API key comes from ``FTC_API_KEY`` or is generated on
first start and kept in the data directory (see :mod:`service.api.auth`).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from library_store.database import DEFAULT_DATA_DIR, resolve_url
from service.logs import LogFormat
from service.vocabulary import AdaptationMethod

#: N: transitions buffered after a fault event (the paper's 500).
BUFFER_STEPS = 500
#: Online fine-tuning budget after a fault (the paper's 40,000 steps).
FINETUNE_BUDGET = 40_000
#: twin: the gate's horizon (a whole episode) and margin, as the experiments measured the gate
#: (service.experiments.runs.ExperimentConfig's defaults; the same numbers, kept here so the settings stay
#: light: no torch)
GATE_HORIZON = 300
GATE_MARGIN = 0.005
#: twin: standard errors of the start-by-start difference a PPO policy's lead over a rule must survive at
#: the gate (service.control.pipeline.GateStage; 0: the gate before 2026-12-25)
GATE_EVIDENCE = 1.0
#: twin: K, live steps between re-identifications of the twin while a controller flies unchanged
REIDENTIFY_EVERY = 2_000
#: twin: live steps between the fine-tuning checks of a PPO policy fine-tuned live on a trusted twin
FINETUNE_CHECK_EVERY = 4_000


class Settings(BaseSettings):
    """Everything the processes read from the environment."""

    model_config = SettingsConfigDict(env_prefix="FTC_", env_file=None, extra="ignore")

    data_dir: Path = Field(
        default=DEFAULT_DATA_DIR, description="Where the embedded database, keys and logs live."
    )
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; default is SQLite at <data_dir>/library.db."
    )
    api_key: str | None = Field(default=None, description="API key for /v1 routes; generated when unset.")
    host: str = "127.0.0.1"
    port: int = 8000
    buffer_steps: int = Field(
        default=BUFFER_STEPS, ge=1, description="N: transitions buffered after a fault event."
    )
    finetune_steps: int = Field(
        default=FINETUNE_BUDGET, ge=0, description="Online fine-tuning budget after a fault."
    )
    scorer: str = Field(default="seed-return", description="paper: the scorer that ranks the library.")
    untrusted_scorer: str = Field(
        default="extant",
        description="twin: the model-free scorer that ranks the library when the twin is not trusted "
        "(identification failed or did not explain the buffer); extant keeps the extant policy (never worse "
        "than doing nothing); importance swaps in a policy when the buffer's importance-weighted lower bound "
        "says it is better (it gained on some mismatched faults and lost on others: docs/results).",
    )
    adaptation: AdaptationMethod = Field(
        default=AdaptationMethod.TWIN,
        description="twin (the default): rank policies and rules on the identified twin, rehearse, gate what "
        "flies, watch it live; paper: rank with FTC_SCORER and fine-tune the pick.",
    )
    gate_margin: float = Field(
        default=GATE_MARGIN, ge=0.0, le=1.0, allow_inf_nan=False,
        description="twin: a PPO policy flies unless a rule's gate score beats it by more than this share.",
    )
    gate_evidence: float = Field(
        default=GATE_EVIDENCE, ge=0.0, le=10.0, allow_inf_nan=False,
        description="twin: a PPO policy's gate lead over a rule, less this many standard errors of the "
        "start-by-start difference of their twin returns, must stay within the margin (0: the lead alone).",
    )
    gate_horizon: int = Field(
        default=GATE_HORIZON, ge=1,
        description="twin: steps of the twin roll-outs the gate scores every candidate over (the ranking's "
        "are shorter).",
    )
    max_mpc_plants: int = Field(
        default=50, ge=0, description="twin: most plants that fly MPC at once (each MPC step costs 1-4 ms)."
    )
    mpc_planner: bool = Field(
        default=True,
        description="twin: plan MPC-flown steps one step ahead in a planner process, off the serving "
        "process (false: plan each MPC step inline, holding the interpreter lock 2-4 ms). Never in lockstep.",
    )
    helper_cpus: str = Field(
        default="auto",
        description="the CPUs of the helper processes (PPO learner, rehearsals, MPC planner): auto (every "
        "CPU but the first, when there are two or more: the first is left to the serving process), any "
        "(wherever the kernel puts them) or a list such as 1,3-5.",
    )
    background_scheduling: Literal["batch", "idle"] = Field(
        default="batch",
        description="the scheduling class of the background helpers (PPO learner, rehearsals; the MPC "
        "planner, on the control path, stays batch): batch (SCHED_BATCH at lower nice: a fair share of "
        "CPU, never preempting on wake-up) or idle (SCHED_IDLE: only CPU time no other task wants, "
        "preempted at once by any task that wakes; best for a controller on a machine of its own, where "
        "it lowered the other plants' step p99 beside MPC and a rehearsal; on a machine busy with other "
        "work, the learner and the rehearsals may get almost no CPU).",
    )
    mpc_plan_tolerance: float = Field(
        default=1e-4, ge=0.0, le=0.1, allow_inf_nan=False,
        description="twin: most distance (m, every level) between a measurement and the levels the planner "
        "predicted for a plan made ahead to fly; else the step waits for a plan of the measured levels.",
    )
    rehearsal_steps: int = Field(
        default=20_000, ge=0,
        description="twin: most PPO steps a rehearsal of the best-ranked policy takes on the twin (0: none).",
    )
    rehearsal_wall_s: float = Field(
        default=60.0, gt=0.0, le=3_600.0, allow_inf_nan=False,
        description="twin: most wall seconds of a rehearsal (its process is stopped past this plus a grace).",
    )
    rehearsal_imitation: bool = Field(
        default=True, description="twin: a rehearsal first imitates MPC on the twin (behaviour cloning)."
    )
    rehearsal_imitation_rounds: int = Field(
        default=4, ge=1, le=20,
        description="twin: rounds of that imitation: 1 clones the states MPC visits; each further round "
        "(DAgger) has MPC label the states the cloned policy reaches, and clones again on all of them.",
    )
    twin_learning_rounds: int = Field(
        default=3, ge=0,
        description="twin: while a rule the gate chose flies, rehearsal rounds that go on fine-tuning the "
        "best PPO policy found on the twin, each followed by the gate, until a policy beats the rule "
        "(0: none).",
    )
    reidentify_every: int = Field(
        default=REIDENTIFY_EVERY, ge=0,
        description="K; twin: while a controller flies unchanged on a trusted twin (a rule; a PPO policy "
        "without live exploration), the fault is re-identified from the latest N live transitions every K "
        "live steps, in the adaptation's worker; an explained fit becomes the twin (0: off). 2000 = 6.7 "
        "episodes: 20 refits over the default 40,000-step budget from windows of N = 500 that never "
        "overlap, each fit 0.5-2 s of one core (docs/performance.md), and longer than the 900 steps the "
        "monitor's M = 3 episodes take, so each prediction can be judged before the next refit.",
    )
    finetune_check_every: int = Field(
        default=FINETUNE_CHECK_EVERY, ge=0,
        description="twin: while the gated PPO policy is fine-tuned live on a trusted twin, every this many "
        "live steps the gate is asked again, in the adaptation's worker, between the policy as it now is "
        "and the rules; when a rule now beats it by more than the gate's margin, fine-tuning stops and "
        "that rule flies, watched by the live monitor (0: off). 4000 = 8 PPO updates, 10 checks over the "
        "default budget, each a few tenths of a second of one core (docs/performance.md).",
    )
    finetune_check_margin: float | None = Field(
        default=None, ge=0.0, lt=1.0, allow_inf_nan=False,
        description="twin: how far (a share of the rule's twin score) the policy fine-tuned live may fall "
        "behind the best rule at a fine-tuning check and keep learning (unset: FTC_GATE_MARGIN, the "
        "gate's own).",
    )
    max_rehearsals: int = Field(
        default=1, ge=0, description="twin: most rehearsals at once; a fault past it skips its rehearsal."
    )
    live_exploration: bool = Field(
        default=True,
        description="twin: fine-tune the gated PPO policy with PPO on the live plant; false: it flies its "
        "deterministic action and nothing learns on live data.",
    )
    monitor_tolerance: float = Field(
        default=0.25, ge=0.0, le=10.0, allow_inf_nan=False,
        description="twin: a live episode is clearly worse when its return is below the twin's pessimistic "
        "prediction (an untrusted twin's live gate: its reward per step below the extant policy's in the "
        "buffer) by more than this share of that reference's magnitude.",
    )
    monitor_episodes: int = Field(
        default=3, ge=0,
        description="M: clearly worse live episodes in a row that roll back to the gate's fallback (an "
        "untrusted twin's live gate: to the extant policy) (0: off).",
    )
    checkpoint_every: int = Field(default=5, ge=1, description="K: PPO updates between checkpoints.")
    lockstep: bool = Field(default=False, description="Run PPO updates in the control thread (reproducible).")
    seed: int | None = Field(
        default=None,
        description="In lockstep: seed of every adaptation's random streams (seeded at the fault event).",
    )
    sensor_noise: float = Field(
        default=0.0,
        ge=0.0,
        le=0.1,
        allow_inf_nan=False,
        description="Standard deviation (m) of the level sensors, as fault identification assumes it.",
    )
    max_body_bytes: int = 65_536
    max_plants: int = Field(
        default=1_000, ge=1, description="Most plants one controller serves; a new plant past it gets a 409."
    )
    log_level: str = "INFO"
    log_format: LogFormat = Field(
        default=LogFormat.TEXT, description="Log lines as text, or one JSON object per line (production)."
    )

    def resolved_database_url(self) -> str:
        """The database URL in use: FTC_DATABASE_URL, or SQLite inside the data directory."""
        return resolve_url(self.database_url, self.data_dir)

    @field_validator("helper_cpus")
    @classmethod
    def _helper_cpus_resolve(cls, value: str) -> str:
        from service.scheduling import resolve_helper_cpus

        resolve_helper_cpus(value)  # a ValueError names what is wrong
        return value.strip().lower()


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Settings read once per process (tests construct ``Settings`` directly instead)."""
    return Settings()
