"""The policy library: SQL-backed store of policies, faults, fault events, adaptations and active policies.

:class:`LibraryStore` is the only code that talks to the database; :mod:`library_store.migrate` brings a
database to the schema the code needs (``ftc db upgrade``).
"""

from library_store.errors import (
    AdaptationNotFoundError,
    ArtifactIntegrityError,
    ArtifactValidationError,
    DatabaseUnavailableError,
    FaultSpecInvalidError,
    LibraryError,
    PolicyNotFoundError,
    SchemaNotAtHeadError,
)
from library_store.models import ADAPTATION_STATUSES, POLICY_STATUSES
from library_store.records import AdaptationRecord, FaultEventRecord, PlantRecord, PolicyRecord
from library_store.store import LibraryStore

__all__ = [
    "ADAPTATION_STATUSES",
    "POLICY_STATUSES",
    "AdaptationNotFoundError",
    "AdaptationRecord",
    "ArtifactIntegrityError",
    "ArtifactValidationError",
    "DatabaseUnavailableError",
    "FaultEventRecord",
    "FaultSpecInvalidError",
    "LibraryError",
    "LibraryStore",
    "PlantRecord",
    "PolicyNotFoundError",
    "PolicyRecord",
    "SchemaNotAtHeadError",
]
