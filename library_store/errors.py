"""Errors raised by the policy library.

Every error a user can cause (a bad import, an unknown id, a database that needs upgrading) has its own
class so that the CLI and the API can turn it into one clear line or a 4xx answer.
"""

from __future__ import annotations


class LibraryError(Exception):
    """Base class of the policy library's errors."""


class SchemaNotAtHeadError(LibraryError):
    """The database schema is missing or not at the latest migration; ``ftc db upgrade`` fixes it."""

    def __init__(self, current: str | None, head: str, url: str) -> None:
        self.current = current
        self.head = head
        self.url = url
        found = f"revision {current}" if current else "no schema"
        super().__init__(
            f"the policy library database {url} has {found}, the code needs revision {head}: "
            "run `ftc db upgrade` to bring it to head"
        )


class DatabaseUnavailableError(LibraryError):
    """The library's database could not be reached."""

    def __init__(self, url: str, reason: object) -> None:
        self.url = url
        super().__init__(f"cannot reach the policy library database {url}: {' '.join(str(reason).split())}")


class PolicyNotFoundError(LibraryError, LookupError):
    """No policy with that id."""

    def __init__(self, policy_id: int) -> None:
        self.policy_id = policy_id
        super().__init__(f"policy {policy_id} does not exist")


class AdaptationNotFoundError(LibraryError, LookupError):
    """No adaptation with that id."""

    def __init__(self, adaptation_id: int) -> None:
        self.adaptation_id = adaptation_id
        super().__init__(f"adaptation {adaptation_id} does not exist")


class ArtifactIntegrityError(LibraryError):
    """A stored artifact's bytes no longer match the sha256 recorded for its policy."""

    def __init__(self, policy_id: int, name: str, expected: str, actual: str) -> None:
        self.policy_id = policy_id
        self.name = name
        self.expected = expected
        self.actual = actual
        super().__init__(
            f"artifact of policy {policy_id} ({name}) is corrupt: sha256 {actual[:12]}... "
            f"does not match the recorded {expected[:12]}...; refusing to load it"
        )


class ArtifactValidationError(LibraryError, ValueError):
    """Bytes offered as a policy are not an SB3 PPO model for FuelTanks-v0."""


class FaultSpecInvalidError(LibraryError, ValueError):
    """A fault given to the library could not be understood."""
