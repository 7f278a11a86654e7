"""Policy <-> bytes: SB3 zip archives, their sha256, and the checks made before a policy is trusted.

SB3 archives can carry pickled objects, so nothing here unpickles bytes it has not first checked:
:func:`inspect_artifact` reads only the archive's JSON metadata ("data") and plain-text members, and
:func:`load_ppo` is only reached after that inspection passed (and, for stored artifacts, after the sha256
recorded in SQL matched).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import zipfile
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from library_store.errors import ArtifactValidationError

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3 import PPO

logger = logging.getLogger(__name__)

ALGORITHM = "PPO"
# Attributes only PPO saves among SB3's algorithms (A2C has no clip range, epochs or minibatches).
_PPO_ATTRIBUTES = ("clip_range", "n_epochs", "batch_size", "n_steps")
_REQUIRED_MEMBERS = ("data", "policy.pth")
_SYSTEM_INFO_KEYS = {"Stable-Baselines3": "sb3", "PyTorch": "torch", "Gymnasium": "gymnasium"}


@dataclass(frozen=True)
class SpaceSignature:
    """The observation and action spaces of a policy, as ``str(space)`` (for example ``MultiBinary(6)``)."""

    observation: str
    action: str


@dataclass(frozen=True)
class ArtifactInfo:
    """What the archive says about itself, read without unpickling anything."""

    algorithm: str
    spaces: SpaceSignature
    sb3_version: str
    torch_version: str
    gymnasium_version: str
    sha256: str
    size: int
    hyperparameters: dict[str, Any]


# PPO settings worth recording with a policy, read from the archive's metadata.
_HYPERPARAMETERS = (
    "learning_rate",
    "n_steps",
    "batch_size",
    "n_epochs",
    "gamma",
    "gae_lambda",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "normalize_advantage",
    "target_kl",
    "use_sde",
    "policy_kwargs",
    "n_envs",
)


def _hyperparameters_from_metadata(data: dict[str, Any]) -> dict[str, Any]:
    found: dict[str, Any] = {}
    for name in _HYPERPARAMETERS:
        value = data.get(name)
        if isinstance(value, bool | int | float | str) or value is None:
            found[name] = value
        elif isinstance(value, dict) and ":serialized:" not in value:
            found[name] = value
    clip_range = data.get("clip_range")
    if isinstance(clip_range, dict) and "value_schedule" in clip_range:
        found["clip_range"] = clip_range["value_schedule"]
    return found


def sha256_hex(content: bytes) -> str:
    """Hex sha256 of ``content``."""
    return hashlib.sha256(content).hexdigest()


def signature_of(observation_space: gym.Space[Any], action_space: gym.Space[Any]) -> SpaceSignature:
    """The signature of a pair of gymnasium spaces."""
    return SpaceSignature(observation=str(observation_space), action=str(action_space))


def expected_spaces() -> tuple[gym.Space[Any], gym.Space[Any]]:
    """FuelTanks-v0's observation and action spaces, from the simulator (imported lazily)."""
    import gymnasium as gym

    import simulator  # noqa: F401  (registers FuelTanks-v0)

    env = gym.make("FuelTanks-v0")
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def model_to_bytes(model: PPO) -> bytes:
    """The SB3 zip archive of ``model`` (what ``model.save`` writes), as bytes."""
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


def _space_signature_from_metadata(entry: Any, role: str) -> str:
    """``str(space)`` rebuilt from the JSON description SB3 writes next to the pickled space."""
    if not isinstance(entry, dict) or ":type:" not in entry:
        raise ArtifactValidationError(f"the archive's metadata has no {role} space")
    type_name = str(entry[":type:"]).strip("<>'").removeprefix("class '").rsplit(".", 1)[-1]
    if type_name == "Box":
        try:
            shape = tuple(int(n) for n in entry["_shape"])
            return f"Box({entry['low_repr']}, {entry['high_repr']}, {shape}, {entry['dtype']})"
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactValidationError(f"the archive's {role} space is an unreadable Box") from exc
    if type_name == "MultiBinary":
        n = entry.get("n")
        return f"MultiBinary({n})"
    if type_name == "Discrete":
        return f"Discrete({entry.get('n')})"
    return type_name


def _read_versions(archive: zipfile.ZipFile) -> dict[str, str]:
    versions = {"sb3": "unknown", "torch": "unknown", "gymnasium": "unknown"}
    if "system_info.txt" in archive.namelist():
        text = archive.read("system_info.txt").decode("utf-8", errors="replace")
        for line in text.splitlines():
            label, _, value = line.strip().lstrip("- ").partition(":")
            if label in _SYSTEM_INFO_KEYS:
                versions[_SYSTEM_INFO_KEYS[label]] = value.strip()
    if versions["sb3"] == "unknown" and "_stable_baselines3_version" in archive.namelist():
        versions["sb3"] = archive.read("_stable_baselines3_version").decode("utf-8", errors="replace").strip()
    return versions


def inspect_artifact(content: bytes) -> ArtifactInfo:
    """Check that ``content`` is an SB3 PPO archive and read its spaces and versions, without unpickling.

    :raises ArtifactValidationError: naming the problem (not a zip, not an SB3 archive, not PPO, an SB3
        major version other than the installed one).
    """
    if not content:
        raise ArtifactValidationError("the file is empty, not an SB3 zip archive")
    if not zipfile.is_zipfile(io.BytesIO(content)):
        raise ArtifactValidationError("the file is not a zip archive, so not an SB3 model")
    try:
        with zipfile.ZipFile(io.BytesIO(content)) as archive:
            members = archive.namelist()
            missing = [member for member in _REQUIRED_MEMBERS if member not in members]
            if missing:
                raise ArtifactValidationError(
                    f"the zip archive is not an SB3 model: it lacks {', '.join(missing)}"
                )
            try:
                data = json.loads(archive.read("data").decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ArtifactValidationError("the SB3 archive's 'data' member is not JSON") from exc
            versions = _read_versions(archive)
    except zipfile.BadZipFile as exc:
        raise ArtifactValidationError(f"the zip archive is damaged: {exc}") from exc
    if not isinstance(data, dict):
        raise ArtifactValidationError("the SB3 archive's 'data' member is not a JSON object")
    policy_class = data.get("policy_class")
    policy_module = policy_class.get("__module__") if isinstance(policy_class, dict) else None
    if policy_module is None or not str(policy_module).startswith("stable_baselines3."):
        raise ArtifactValidationError("the archive's policy is not a Stable-Baselines3 policy class")
    absent = [name for name in _PPO_ATTRIBUTES if name not in data]
    if absent:
        raise ArtifactValidationError(
            f"the SB3 archive is not a PPO model (it has no {', '.join(absent)}); "
            "only PPO policies are stored"
        )
    installed_sb3 = _installed_version("stable_baselines3")
    if versions["sb3"] != "unknown" and versions["sb3"].split(".")[0] != installed_sb3.split(".")[0]:
        raise ArtifactValidationError(
            f"the archive was saved by Stable-Baselines3 {versions['sb3']}, "
            f"incompatible with the installed {installed_sb3}"
        )
    spaces = SpaceSignature(
        observation=_space_signature_from_metadata(data.get("observation_space"), "observation"),
        action=_space_signature_from_metadata(data.get("action_space"), "action"),
    )
    return ArtifactInfo(
        algorithm=ALGORITHM,
        spaces=spaces,
        sb3_version=versions["sb3"],
        torch_version=versions["torch"],
        gymnasium_version=versions["gymnasium"],
        sha256=sha256_hex(content),
        size=len(content),
        hyperparameters=_hyperparameters_from_metadata(data),
    )


def check_signature(found: SpaceSignature, expected: SpaceSignature, what: str = "the policy") -> None:
    """Raise :class:`ArtifactValidationError` unless the two signatures are equal, naming the mismatch."""
    problems = []
    if found.observation != expected.observation:
        problems.append(f"observation space {found.observation} (FuelTanks-v0 has {expected.observation})")
    if found.action != expected.action:
        problems.append(f"action space {found.action} (FuelTanks-v0 has {expected.action})")
    if problems:
        raise ArtifactValidationError(f"{what} does not fit FuelTanks-v0: it has " + " and ".join(problems))


def check_spaces(
    observation_space: gym.Space[Any],
    action_space: gym.Space[Any],
    expected: tuple[gym.Space[Any], gym.Space[Any]],
    what: str = "the policy",
) -> None:
    """Raise :class:`ArtifactValidationError` unless the spaces equal FuelTanks-v0's (bounds included)."""
    if observation_space != expected[0] or action_space != expected[1]:
        check_signature(signature_of(observation_space, action_space), signature_of(*expected), what)
        raise ArtifactValidationError(f"{what} has spaces that differ from FuelTanks-v0's in their bounds")


def load_ppo(content: bytes, device: str = "cpu") -> PPO:
    """Unpickle an archive that :func:`inspect_artifact` has accepted into an SB3 PPO model.

    :raises ArtifactValidationError: when SB3 cannot load it.
    """
    from stable_baselines3 import PPO

    try:
        return PPO.load(io.BytesIO(content), device=device)
    except Exception as exc:  # SB3 raises many kinds (KeyError, RuntimeError, pickle errors) on bad input
        raise ArtifactValidationError(f"Stable-Baselines3 could not load the archive as PPO: {exc}") from exc


def _installed_version(distribution: str) -> str:
    from importlib.metadata import version

    return version(distribution)


def installed_versions() -> dict[str, str]:
    """Versions of SB3, torch and gymnasium in this process (recorded with policies built here)."""
    return {
        "sb3": _installed_version("stable_baselines3"),
        "torch": _installed_version("torch"),
        "gymnasium": _installed_version("gymnasium"),
    }
