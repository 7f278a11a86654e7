"""LibraryStore: the only code that talks to the policy library's database.

Every method runs in its own short transaction and returns frozen records. Writes that can race with
other processes (new policy versions, new faults, fault events, plants) use insert-or-ignore plus a row
lock, and a failed attempt is rolled back before it is retried, so concurrent writers on SQLite (WAL, busy
timeout) and PostgreSQL get distinct versions and never reuse one.

Size: one class over six tables, kept in one module because every method shares its session, retry and
record-building helpers; the models, the records and the serialisation live beside it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

from sqlalchemy import Engine, func, select, text, update
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

import library_store.serialization as serialization
from library_store.database import make_engine
from library_store.errors import (
    AdaptationNotFoundError,
    ArtifactIntegrityError,
    ArtifactValidationError,
    DatabaseUnavailableError,
    LibraryError,
    PolicyNotFoundError,
    SchemaNotAtHeadError,
)
from library_store.fault_keys import CanonicalFault, canonical_fault
from library_store.migrate import current_revision, head_revision
from library_store.models import (
    ADAPTATION_FINAL_STATUSES,
    ADAPTATION_STATUSES,
    POLICY_STATUSES,
    AdaptationRow,
    FaultEventRow,
    FaultRow,
    PlantRow,
    PolicyArtifactRow,
    PolicyNameRow,
    PolicyRow,
    utcnow,
)
from library_store.records import (
    AdaptationRecord,
    FaultEventRecord,
    PlantRecord,
    PolicyRecord,
    as_utc,
)
from simulator.backoff import Backoff

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3 import PPO

logger = logging.getLogger(__name__)

T = TypeVar("T")

_WRITE_ATTEMPTS = 8
#: Waits between attempts of a write that lost a race: 20 ms, doubling, at most 0.5 s.
_RETRY_FIRST_S = 0.02
_RETRY_MAX_S = 0.5
_ADAPTATION_FIELDS = frozenset(
    {
        "status",
        "scorer",
        "buffer_summary",
        "scores",
        "chosen_policy_id",
        "resulting_policy_id",
        "checkpoint_policy_id",
        "progress",
        "identification",
        "error",
        "fault_event_id",
    }
)


class _PreparedArtifact:
    """Validated artifact bytes and what they say about themselves, ready to be inserted."""

    def __init__(self, content: bytes, info: serialization.ArtifactInfo) -> None:
        self.content = content
        self.info = info


class LibraryStore:
    """SQL-backed library of policies, faults, fault events, adaptations and plants' active policies.

    Use :meth:`open` (checks the schema is at head); the constructor takes an engine as it is.
    """

    def __init__(
        self,
        engine: Engine,
        *,
        expected_spaces: tuple[gym.Space[Any], gym.Space[Any]] | None = None,
    ) -> None:
        self.engine = engine
        self._sessions = sessionmaker(engine, expire_on_commit=False)
        self._expected_spaces = expected_spaces

    # ----------------------------------------------------------------------------------------- lifecycle
    @classmethod
    def open(
        cls,
        url: str | None = None,
        *,
        check_schema: bool = True,
        expected_spaces: tuple[gym.Space[Any], gym.Space[Any]] | None = None,
    ) -> LibraryStore:
        """Connect to ``url`` (default: the settings' URL, SQLite under FTC_DATA_DIR).

        :raises SchemaNotAtHeadError: when ``check_schema`` and the schema is not at the newest migration
            (the message says to run ``ftc db upgrade``).
        """
        engine = make_engine(url)
        if check_schema:
            try:
                current = current_revision(engine)
            except OperationalError as exc:
                engine.dispose()
                raise DatabaseUnavailableError(
                    engine.url.render_as_string(hide_password=True), exc.orig or exc
                ) from exc
            head = head_revision()
            if current != head:
                engine.dispose()
                raise SchemaNotAtHeadError(current, head, engine.url.render_as_string(hide_password=True))
        return cls(engine, expected_spaces=expected_spaces)

    @property
    def url(self) -> str:
        """The database URL, password hidden."""
        return self.engine.url.render_as_string(hide_password=True)

    def close(self) -> None:
        """Release the connection pool."""
        self.engine.dispose()

    def __enter__(self) -> LibraryStore:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def ping(self) -> bool:
        """Whether the database answers (for /readyz)."""
        try:
            with self.engine.connect() as connection:
                connection.execute(text("SELECT 1"))
            return True
        except OperationalError:
            return False

    def schema_at_head(self) -> bool:
        """Whether the schema is at the newest migration."""
        return current_revision(self.engine) == head_revision()

    @property
    def expected_spaces(self) -> tuple[gym.Space[Any], gym.Space[Any]]:
        """FuelTanks-v0's spaces, which every stored policy must have."""
        if self._expected_spaces is None:
            self._expected_spaces = serialization.expected_spaces()
        return self._expected_spaces

    # ------------------------------------------------------------------------------------ transactions
    @contextmanager
    def _transaction(self) -> Iterator[Session]:
        with self._sessions() as session, session.begin():
            yield session

    def _write(self, work: Callable[[Session], T]) -> T:
        """Run ``work`` in a transaction, retrying on races (unique violations, locks, deadlocks).

        Each failed attempt is rolled back before the next one starts.
        """
        delays = Backoff(_RETRY_FIRST_S, _RETRY_MAX_S)
        for attempt in range(1, _WRITE_ATTEMPTS + 1):
            session = self._sessions()
            try:
                with session.begin():
                    return work(session)
            except (IntegrityError, OperationalError) as exc:
                session.rollback()
                if attempt == _WRITE_ATTEMPTS or not _is_transient(exc):
                    raise
                logger.debug("write attempt %d failed (%s); retrying", attempt, type(exc.orig).__name__)
                time.sleep(delays.next_delay())
            finally:
                session.close()
        raise AssertionError("unreachable")

    def _insert(self, table: Any) -> Any:
        """The dialect's INSERT (with ``on_conflict_do_nothing``/``..._update``)."""
        dialect = self.engine.dialect.name
        if dialect == "sqlite":
            from sqlalchemy.dialects import sqlite

            return sqlite.insert(table)
        if dialect == "postgresql":
            from sqlalchemy.dialects import postgresql

            return postgresql.insert(table)
        raise LibraryError(f"unsupported database {dialect!r}: use SQLite or PostgreSQL")

    # ----------------------------------------------------------------------------------------- policies
    def _prepare_artifact(self, model_or_zip_bytes: PPO | bytes, what: str, load_check: bool = True
                          ) -> _PreparedArtifact:
        """Validate a model or an archive before anything is written; raises ArtifactValidationError.

        An archive is inspected (zip, metadata, spaces) and, with ``load_check``, also loaded with SB3.
        """
        if isinstance(model_or_zip_bytes, bytes | bytearray | memoryview):
            content = bytes(model_or_zip_bytes)
            info = serialization.inspect_artifact(content)
            expected = serialization.signature_of(*self.expected_spaces)
            serialization.check_signature(info.spaces, expected, what)
            if not load_check:
                return _PreparedArtifact(content, info)
            model = serialization.load_ppo(content)
            serialization.check_spaces(
                model.observation_space, model.action_space, self.expected_spaces, what
            )
            return _PreparedArtifact(content, info)
        from stable_baselines3 import PPO

        if not isinstance(model_or_zip_bytes, PPO):
            raise ArtifactValidationError(
                f"{what} is a {type(model_or_zip_bytes).__name__}, not an SB3 PPO model or its zip bytes"
            )
        model = model_or_zip_bytes
        serialization.check_spaces(model.observation_space, model.action_space, self.expected_spaces, what)
        content = serialization.model_to_bytes(model)
        return _PreparedArtifact(content, serialization.inspect_artifact(content))

    def add_policy(
        self,
        model_or_zip_bytes: PPO | bytes,
        *,
        name: str,
        fault: Any = None,
        parent_id: int | None = None,
        hyperparameters: dict[str, Any] | None = None,
        training: dict[str, Any] | None = None,
        seed: int | None = None,
        status: str = "active",
        load_check: bool = True,
    ) -> PolicyRecord:
        """Store a policy and return its record (with its id and the next version of ``name``).

        :param model_or_zip_bytes: an SB3 PPO model, or the bytes of its zip archive (validated: an SB3 PPO
            archive whose spaces are FuelTanks-v0's).
        :param load_check: also load an archive with SB3 before storing it (a few milliseconds). The
            controller turns it off for the checkpoints its own learner process wrote, which are stored
            every few updates from a thread of the serving process; the zip, its metadata and its spaces
            are still checked, and the sha256 is verified on every load.
        :param name: the policy's name; versions are counted per name and never reused.
        :param fault: the fault it was learned for, anything ``simulator.faults.parse_fault`` accepts.
        :param parent_id: the policy it was fine-tuned from (lineage).
        :param hyperparameters: recorded as given; by default the PPO settings read from the archive.
        :param training: the training summary (for example ``{"mean_return": ..., "steps": ...}``).
        :raises ArtifactValidationError: when the model or bytes are not acceptable (nothing is written).
        :raises PolicyNotFoundError: when ``parent_id`` does not exist (nothing is written).
        """
        prepared = self._prepare_artifact(model_or_zip_bytes, f"policy {name!r}", load_check)
        fault_row = canonical_fault(fault)
        _check_policy_status(status)
        return self._write(
            lambda session: self._insert_policy(
                session, prepared, name, fault_row, parent_id, hyperparameters, training, seed, status
            )
        )

    def _insert_policy(
        self,
        session: Session,
        prepared: _PreparedArtifact,
        name: str,
        fault: CanonicalFault | None,
        parent_id: int | None,
        hyperparameters: dict[str, Any] | None,
        training: dict[str, Any] | None,
        seed: int | None,
        status: str,
    ) -> PolicyRecord:
        # The first statement writes, so SQLite takes its write lock (waiting up to the busy timeout)
        # before anything is read; PostgreSQL locks the name's counter row until commit.
        version = self._allocate_version(session, name)
        fault_id = self._ensure_fault(session, fault) if fault is not None else None
        if parent_id is not None and session.get(PolicyRow, parent_id) is None:
            raise PolicyNotFoundError(parent_id)
        info = prepared.info
        row = PolicyRow(
            name=name,
            version=version,
            fault_id=fault_id,
            parent_id=parent_id,
            algorithm=info.algorithm,
            hyperparameters=dict(hyperparameters) if hyperparameters is not None else info.hyperparameters,
            training=dict(training or {}),
            seed=seed,
            sb3_version=info.sb3_version,
            torch_version=info.torch_version,
            gymnasium_version=info.gymnasium_version,
            observation_space=info.spaces.observation,
            action_space=info.spaces.action,
            sha256=info.sha256,
            size_bytes=info.size,
            status=status,
            created_at=utcnow(),
        )
        session.add(row)
        session.flush()
        session.add(PolicyArtifactRow(policy_id=row.id, content=prepared.content))
        fault_obj = session.get(FaultRow, fault_id) if fault_id is not None else None
        logger.info("stored policy %d (%s v%d, %d bytes)", row.id, name, version, info.size)
        return _policy_record(row, fault_obj)

    def _allocate_version(self, session: Session, name: str) -> int:
        session.execute(
            self._insert(PolicyNameRow)
            .values(name=name, last_version=0)
            .on_conflict_do_nothing(index_elements=["name"])
        )
        return int(
            session.execute(
                update(PolicyNameRow)
                .where(PolicyNameRow.name == name)
                .values(last_version=PolicyNameRow.last_version + 1)
                .returning(PolicyNameRow.last_version)
                .execution_options(synchronize_session=False)
            ).scalar_one()
        )

    def _ensure_fault(self, session: Session, fault: CanonicalFault) -> int:
        session.execute(
            self._insert(FaultRow)
            .values(
                key=fault.key, name=fault.name, category=fault.category, spec=fault.spec, created_at=utcnow()
            )
            .on_conflict_do_nothing(index_elements=["key"])
        )
        return int(session.execute(select(FaultRow.id).where(FaultRow.key == fault.key)).scalar_one())

    def list_policies(
        self,
        fault_key: str | None = None,
        category: str | None = None,
        status: str | None = None,
        parent_id: int | None = None,
        *,
        name: str | None = None,
        after_id: int | None = None,
        limit: int | None = None,
    ) -> list[PolicyRecord]:
        """Policies matching every filter given, oldest first; artifacts are not read.

        :param after_id: only policies with a larger id (keyset paging: pass the last id of a page)
        :param limit: at most this many (None: all)
        """
        query = select(PolicyRow, FaultRow).outerjoin(FaultRow, PolicyRow.fault_id == FaultRow.id)
        if fault_key is not None:
            query = query.where(FaultRow.key == fault_key)
        if category is not None:
            query = query.where(FaultRow.category == category)
        if status is not None:
            query = query.where(PolicyRow.status == status)
        if parent_id is not None:
            query = query.where(PolicyRow.parent_id == parent_id)
        if name is not None:
            query = query.where(PolicyRow.name == name)
        if after_id is not None:
            query = query.where(PolicyRow.id > after_id)
        with self._transaction() as session:
            rows = session.execute(query.order_by(PolicyRow.id).limit(limit)).all()
            return [_policy_record(policy, fault) for policy, fault in rows]

    def get_policy(self, policy_id: int) -> PolicyRecord:
        """The policy with id ``policy_id``; raises :class:`PolicyNotFoundError`."""
        with self._transaction() as session:
            return self._get_policy(session, policy_id)

    def _get_policy(self, session: Session, policy_id: int) -> PolicyRecord:
        row = session.execute(
            select(PolicyRow, FaultRow)
            .outerjoin(FaultRow, PolicyRow.fault_id == FaultRow.id)
            .where(PolicyRow.id == policy_id)
        ).first()
        if row is None:
            raise PolicyNotFoundError(policy_id)
        return _policy_record(row[0], row[1])

    def lineage(self, policy_id: int) -> list[PolicyRecord]:
        """The policy and its ancestors, root first (retired ancestors included)."""
        chain: list[PolicyRecord] = []
        seen: set[int] = set()
        with self._transaction() as session:
            current: int | None = policy_id
            while current is not None and current not in seen:
                seen.add(current)
                record = self._get_policy(session, current)
                chain.append(record)
                current = record.parent_id
        return list(reversed(chain))

    def find_policy_for_fault(self, fault_key: str, status: str | None = "active") -> PolicyRecord | None:
        """The newest policy learned for the fault with key ``fault_key`` (active ones by default)."""
        query = (
            select(PolicyRow, FaultRow)
            .join(FaultRow, PolicyRow.fault_id == FaultRow.id)
            .where(FaultRow.key == fault_key)
        )
        if status is not None:
            query = query.where(PolicyRow.status == status)
        with self._transaction() as session:
            row = session.execute(query.order_by(PolicyRow.id.desc()).limit(1)).first()
            return _policy_record(row[0], row[1]) if row else None

    def load_artifact(self, policy_id: int) -> bytes:
        """The policy's SB3 zip bytes, after checking them against the recorded sha256.

        :raises ArtifactIntegrityError: when the bytes no longer match (names the policy).
        """
        with self._transaction() as session:
            policy = session.get(PolicyRow, policy_id)
            if policy is None:
                raise PolicyNotFoundError(policy_id)
            content = session.execute(
                select(PolicyArtifactRow.content).where(PolicyArtifactRow.policy_id == policy_id)
            ).scalar_one_or_none()
            name, expected = f"{policy.name} v{policy.version}", policy.sha256
        actual = serialization.sha256_hex(content or b"")
        if content is None or actual != expected:
            raise ArtifactIntegrityError(policy_id, name, expected, actual)
        return bytes(content)

    def load_policy(self, policy_id: int, device: str = "cpu") -> PPO:
        """The policy as an SB3 PPO model; sha256, archive metadata and spaces are checked first."""
        record = self.get_policy(policy_id)
        content = self.load_artifact(policy_id)
        what = f"policy {policy_id} ({record.name} v{record.version})"
        info = serialization.inspect_artifact(content)
        serialization.check_signature(info.spaces, serialization.signature_of(*self.expected_spaces), what)
        model = serialization.load_ppo(content, device=device)
        serialization.check_spaces(model.observation_space, model.action_space, self.expected_spaces, what)
        return model

    def retire_policy(self, policy_id: int) -> PolicyRecord:
        """Mark a policy retired: no longer a candidate, but kept (with its artifact) for lineage."""

        def work(session: Session) -> PolicyRecord:
            result = session.execute(
                update(PolicyRow)
                .where(PolicyRow.id == policy_id)
                .values(status="retired")
                .execution_options(synchronize_session=False)
            )
            if _rowcount(result) == 0:
                raise PolicyNotFoundError(policy_id)
            return self._get_policy(session, policy_id)

        return self._write(work)

    # ------------------------------------------------------------------------------------------- plants
    def set_active_policy(self, plant_id: str, policy_id: int) -> None:
        """Make ``policy_id`` the active policy of ``plant_id`` (creating the plant)."""
        self._write(lambda session: self._set_active(session, plant_id, policy_id))

    def _set_active(self, session: Session, plant_id: str, policy_id: int) -> None:
        if session.get(PolicyRow, policy_id) is None:
            raise PolicyNotFoundError(policy_id)
        now = utcnow()
        statement = self._insert(PlantRow).values(
            plant_id=plant_id, active_policy_id=policy_id, updated_at=now
        )
        session.execute(
            statement.on_conflict_do_update(
                index_elements=["plant_id"], set_={"active_policy_id": policy_id, "updated_at": now}
            )
        )

    def get_active_policy(self, plant_id: str) -> int | None:
        """The active policy id of ``plant_id``, ``None`` for a plant without one."""
        with self._transaction() as session:
            return session.execute(
                select(PlantRow.active_policy_id).where(PlantRow.plant_id == plant_id)
            ).scalar_one_or_none()

    def list_plants(self) -> list[PlantRecord]:
        """Every plant with its active policy, by plant id."""
        with self._transaction() as session:
            rows = session.execute(select(PlantRow).order_by(PlantRow.plant_id)).scalars().all()
            return [_plant_record(row) for row in rows]

    # ------------------------------------------------------------------------------ events, adaptations
    def record_fault_event(
        self, plant_id: str, event_id: str, diagnosis: dict[str, Any] | None
    ) -> tuple[FaultEventRecord, bool]:
        """Record a fault-diagnosis event once; returns ``(record, created)``.

        The same ``(plant_id, event_id)`` again returns the first record and ``created=False`` (and its
        ``adaptation_id``, so a retried event starts nothing new).
        """

        def work(session: Session) -> tuple[FaultEventRecord, bool]:
            inserted = session.execute(
                self._insert(FaultEventRow)
                .values(plant_id=plant_id, event_id=event_id, diagnosis=diagnosis, received_at=utcnow())
                .on_conflict_do_nothing(index_elements=["plant_id", "event_id"])
                .returning(FaultEventRow.id)
            ).scalar_one_or_none()
            row = session.execute(
                select(FaultEventRow).where(
                    FaultEventRow.plant_id == plant_id, FaultEventRow.event_id == event_id
                )
            ).scalar_one()
            return self._event_record(session, row), inserted is not None

        return self._write(work)

    def _event_record(self, session: Session, row: FaultEventRow) -> FaultEventRecord:
        adaptation_id = session.execute(
            select(func.min(AdaptationRow.id)).where(AdaptationRow.fault_event_id == row.id)
        ).scalar_one_or_none()
        return FaultEventRecord(
            id=row.id,
            plant_id=row.plant_id,
            event_id=row.event_id,
            diagnosis=row.diagnosis,
            received_at=as_utc(row.received_at) or row.received_at,
            adaptation_id=adaptation_id,
        )

    def get_fault_event(self, plant_id: str, event_id: str) -> FaultEventRecord | None:
        """The recorded event, or ``None``."""
        with self._transaction() as session:
            row = session.execute(
                select(FaultEventRow).where(
                    FaultEventRow.plant_id == plant_id, FaultEventRow.event_id == event_id
                )
            ).scalar_one_or_none()
            return self._event_record(session, row) if row else None

    def create_adaptation(
        self,
        plant_id: str,
        *,
        fault_event_id: int | None = None,
        status: str = "buffering",
        scorer: str | None = None,
        buffer_summary: dict[str, Any] | None = None,
        scores: list[dict[str, Any]] | None = None,
        chosen_policy_id: int | None = None,
        progress: dict[str, Any] | None = None,
    ) -> AdaptationRecord:
        """Start recording an adaptation of ``plant_id`` (by default in state ``buffering``)."""
        _check_adaptation_status(status)

        def work(session: Session) -> AdaptationRecord:
            now = utcnow()
            row = AdaptationRow(
                plant_id=plant_id,
                fault_event_id=fault_event_id,
                status=status,
                scorer=scorer,
                buffer_summary=buffer_summary,
                scores=scores,
                chosen_policy_id=chosen_policy_id,
                progress=progress,
                created_at=now,
                updated_at=now,
                finished_at=now if status in ADAPTATION_FINAL_STATUSES else None,
            )
            session.add(row)
            session.flush()
            return _adaptation_record(row)

        return self._write(work)

    def update_adaptation(self, adaptation_id: int, **fields: Any) -> AdaptationRecord:
        """Change an adaptation's fields (status, scorer, buffer_summary, scores, chosen_policy_id,
        resulting_policy_id, checkpoint_policy_id, progress, identification, error); a final status sets
        ``finished_at``.
        """
        unknown = set(fields) - _ADAPTATION_FIELDS
        if unknown:
            raise TypeError(f"adaptations have no field(s) {', '.join(sorted(unknown))}")
        if "status" in fields:
            _check_adaptation_status(fields["status"])
        return self._write(lambda session: self._update_adaptation(session, adaptation_id, fields))

    def _update_adaptation(
        self, session: Session, adaptation_id: int, fields: dict[str, Any]
    ) -> AdaptationRecord:
        now = utcnow()
        result = session.execute(
            update(AdaptationRow)
            .where(AdaptationRow.id == adaptation_id)
            .values(updated_at=now, **fields)
            .execution_options(synchronize_session=False)
        )
        if _rowcount(result) == 0:
            raise AdaptationNotFoundError(adaptation_id)
        row = session.get(AdaptationRow, adaptation_id, populate_existing=True)
        assert row is not None
        if row.status in ADAPTATION_FINAL_STATUSES and row.finished_at is None:
            row.finished_at = now
            session.flush()
        return _adaptation_record(row)

    def get_adaptation(self, adaptation_id: int) -> AdaptationRecord:
        """The adaptation with that id; raises :class:`AdaptationNotFoundError`."""
        with self._transaction() as session:
            row = session.get(AdaptationRow, adaptation_id)
            if row is None:
                raise AdaptationNotFoundError(adaptation_id)
            return _adaptation_record(row)

    def list_adaptations(
        self,
        plant_id: str | None = None,
        status: str | None = None,
        *,
        after_id: int | None = None,
        limit: int | None = None,
    ) -> list[AdaptationRecord]:
        """Adaptations matching the filters, oldest first (``after_id``/``limit`` page as for policies)."""
        query = select(AdaptationRow)
        if plant_id is not None:
            query = query.where(AdaptationRow.plant_id == plant_id)
        if status is not None:
            query = query.where(AdaptationRow.status == status)
        if after_id is not None:
            query = query.where(AdaptationRow.id > after_id)
        query = query.order_by(AdaptationRow.id).limit(limit)
        with self._transaction() as session:
            return [_adaptation_record(row) for row in session.execute(query).scalars()]

    def interrupt_unfinished_adaptations(self, plant_id: str | None = None) -> list[int]:
        """Mark adaptations left mid-way (by a stopped controller) ``interrupted``; returns their ids."""

        def work(session: Session) -> list[int]:
            query = select(AdaptationRow.id).where(AdaptationRow.status.not_in(ADAPTATION_FINAL_STATUSES))
            if plant_id is not None:
                query = query.where(AdaptationRow.plant_id == plant_id)
            ids = list(session.execute(query).scalars())
            if ids:
                now = utcnow()
                session.execute(
                    update(AdaptationRow)
                    .where(AdaptationRow.id.in_(ids))
                    .values(status="interrupted", updated_at=now, finished_at=now)
                    .execution_options(synchronize_session=False)
                )
            return ids

        return self._write(work)

    def consolidate(
        self,
        adaptation_id: int,
        model: PPO | bytes,
        *,
        name: str,
        fault: Any,
        parent_id: int | None,
        plant_id: str,
        training: dict[str, Any] | None = None,
        hyperparameters: dict[str, Any] | None = None,
        seed: int | None = None,
    ) -> PolicyRecord:
        """In one transaction: store the fine-tuned policy, complete the adaptation with it as its result,
        and make it the plant's active policy. Either all three happen or none does.
        """
        prepared = self._prepare_artifact(model, f"policy {name!r}")
        fault_row = canonical_fault(fault)

        def work(session: Session) -> PolicyRecord:
            record = self._insert_policy(
                session, prepared, name, fault_row, parent_id, hyperparameters, training, seed, "active"
            )
            self._update_adaptation(
                session, adaptation_id, {"status": "completed", "resulting_policy_id": record.id}
            )
            self._set_active(session, plant_id, record.id)
            return record

        return self._write(work)


# ------------------------------------------------------------------------------------------- helpers
def _is_transient(exc: IntegrityError | OperationalError) -> bool:
    """Whether a failed write may succeed when retried (a race, a lock, a deadlock)."""
    if isinstance(exc, IntegrityError):
        message = str(exc.orig).lower()
        return "unique" in message or "duplicate" in message
    message = str(exc.orig).lower()
    return any(word in message for word in ("locked", "busy", "deadlock", "could not serialize"))


def _rowcount(result: Any) -> int:
    """Rows an UPDATE matched (``Session.execute`` types its result as a plain ``Result``)."""
    return int(result.rowcount)


def _check_policy_status(status: str) -> None:
    if status not in POLICY_STATUSES:
        raise ValueError(f"policy status must be one of {', '.join(POLICY_STATUSES)}, not {status!r}")


def _check_adaptation_status(status: str) -> None:
    if status not in ADAPTATION_STATUSES:
        raise ValueError(f"adaptation status must be one of {', '.join(ADAPTATION_STATUSES)}, not {status!r}")


def _policy_record(row: PolicyRow, fault: FaultRow | None) -> PolicyRecord:
    return PolicyRecord(
        id=row.id,
        name=row.name,
        version=row.version,
        fault=fault.spec if fault else None,
        fault_key=fault.key if fault else None,
        fault_name=fault.name if fault else None,
        category=fault.category if fault else None,
        parent_id=row.parent_id,
        algorithm=row.algorithm,
        hyperparameters=row.hyperparameters,
        training=row.training,
        seed=row.seed,
        sb3_version=row.sb3_version,
        torch_version=row.torch_version,
        gymnasium_version=row.gymnasium_version,
        observation_space=row.observation_space,
        action_space=row.action_space,
        sha256=row.sha256,
        size=row.size_bytes,
        status=row.status,
        created_at=as_utc(row.created_at) or row.created_at,
    )


def _plant_record(row: PlantRow) -> PlantRecord:
    return PlantRecord(
        plant_id=row.plant_id,
        active_policy_id=row.active_policy_id,
        updated_at=as_utc(row.updated_at) or row.updated_at,
    )


def _adaptation_record(row: AdaptationRow) -> AdaptationRecord:
    return AdaptationRecord(
        id=row.id,
        plant_id=row.plant_id,
        fault_event_id=row.fault_event_id,
        status=row.status,
        scorer=row.scorer,
        buffer_summary=row.buffer_summary,
        scores=row.scores,
        chosen_policy_id=row.chosen_policy_id,
        resulting_policy_id=row.resulting_policy_id,
        checkpoint_policy_id=row.checkpoint_policy_id,
        progress=row.progress,
        identification=row.identification,
        error=row.error,
        created_at=as_utc(row.created_at) or row.created_at,
        updated_at=as_utc(row.updated_at) or row.updated_at,
        finished_at=as_utc(row.finished_at),
    )
