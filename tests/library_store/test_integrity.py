"""Nothing untrusted is loaded: corrupt blobs are refused, bad imports are rejected and leave no row."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from gymnasium import spaces
from sqlalchemy import func, select, update

from library_store import ArtifactIntegrityError, ArtifactValidationError, LibraryStore
from library_store.models import FaultRow, PolicyArtifactRow, PolicyNameRow, PolicyRow
from tests.library_store.policies import LEAK_TANK1, fuel_tanks_a2c, fuel_tanks_ppo, ppo_on


def _zip_of(model) -> bytes:  # noqa: ANN001
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


def _row_counts(store: LibraryStore) -> tuple[int, ...]:
    with store.engine.connect() as connection:
        return tuple(
            connection.execute(select(func.count()).select_from(table)).scalar_one()
            for table in (PolicyRow, PolicyArtifactRow, FaultRow, PolicyNameRow)
        )


def test_corrupt_artifact_is_refused_naming_the_policy(store: LibraryStore) -> None:
    record = store.add_policy(fuel_tanks_ppo(), name="tampered")
    good = store.load_artifact(record.id)
    flipped = bytearray(good)
    flipped[len(flipped) // 2] ^= 0xFF
    with store.engine.begin() as connection:
        connection.execute(
            update(PolicyArtifactRow)
            .where(PolicyArtifactRow.policy_id == record.id)
            .values(content=bytes(flipped))
        )
    with pytest.raises(ArtifactIntegrityError, match=rf"policy {record.id} \(tampered v1\)"):
        store.load_policy(record.id)
    with pytest.raises(ArtifactIntegrityError, match="sha256"):
        store.load_artifact(record.id)


def _not_sb3_zip() -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("readme.txt", "not a policy")
    return buffer.getvalue()


def _zip_with_bad_metadata() -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("data", "{not json")
        archive.writestr("policy.pth", b"\x00")
    return buffer.getvalue()


@pytest.mark.parametrize(
    ("make_content", "message"),
    [
        (lambda: b"this is plain text, not a zip", "not a zip archive"),
        (lambda: b"", "empty"),
        (_not_sb3_zip, "not an SB3 model"),
        (_zip_with_bad_metadata, "not JSON"),
        (lambda: _zip_of(fuel_tanks_a2c()), "not a PPO model"),
        (
            lambda: _zip_of(ppo_on(spaces.Box(0.0, 1.0, (4,), np.float64), spaces.MultiBinary(6))),
            r"observation space Box\(0.0, 1.0, \(4,\), float64\)",
        ),
        (
            lambda: _zip_of(ppo_on(spaces.Box(0.0, 1.0, (6,), np.float64), spaces.MultiBinary(4))),
            r"action space MultiBinary\(4\)",
        ),
        (
            lambda: _zip_of(ppo_on(spaces.Box(0.0, 2.0, (6,), np.float64), spaces.MultiBinary(6))),
            "observation space",
        ),
        (
            lambda: _zip_of(ppo_on(spaces.Box(0.0, 1.0, (6,), np.float32), spaces.MultiBinary(6))),
            "float32",
        ),
    ],
    ids=[
        "text",
        "empty",
        "zip-not-sb3",
        "bad-metadata",
        "a2c",
        "wrong-observation",
        "wrong-action",
        "wrong-bounds",
        "wrong-dtype",
    ],
)
@pytest.mark.parametrize("load_check", [True, False], ids=["loaded", "inspected-only"])
def test_invalid_artifact_is_rejected_and_leaves_no_row(
    store: LibraryStore, make_content, message: str, load_check: bool
) -> None:  # noqa: ANN001
    # the inspection alone (what checkpoints from the controller's own learner get) catches each case
    before = _row_counts(store)
    with pytest.raises(ArtifactValidationError, match=message):
        store.add_policy(make_content(), name="rejected", fault=LEAK_TANK1, load_check=load_check)
    assert _row_counts(store) == before
    assert store.list_policies(name="rejected") == []


def test_a_model_with_wrong_spaces_is_rejected(store: LibraryStore) -> None:
    before = _row_counts(store)
    with pytest.raises(ArtifactValidationError, match="FuelTanks-v0"):
        store.add_policy(
            ppo_on(spaces.Box(0.0, 1.0, (3,), np.float64), spaces.MultiBinary(6)), name="rejected"
        )
    with pytest.raises(ArtifactValidationError, match="not an SB3 PPO model"):
        store.add_policy(fuel_tanks_a2c(), name="rejected")  # type: ignore[arg-type]
    assert _row_counts(store) == before
