"""Checkpoints of a training run and the small policy files under ``policies/``.

A checkpoint is the whole ``TrainingState`` (parameters, optimiser state, normaliser, RNG key,
step count) serialised with flax (msgpack), beside a JSON file with the configuration, the git
revision, the stage and the SHA-256 of the blob. Both are written to a temporary file and renamed
(files.atomic_write), then the ``latest`` pointer is renamed into place: a run killed at any
moment leaves the previous complete checkpoint as ``latest``. Loading checks the format, the
checksum and every array's shape against the network the configuration builds, and says what
does not match.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from bruce_rl.files import UserError, atomic_write

FORMAT = "bruce-rl-checkpoint/1"
POLICY_FORMAT = "bruce-rl-policy/1"


def git_revision() -> str:
    try:
        root = Path(__file__).resolve().parents[3]
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "") if rev.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _shapes(tree) -> dict:
    flat = flax.traverse_util.flatten_dict(flax.serialization.to_state_dict(tree), sep="/")
    return {k: list(np.shape(v)) for k, v in flat.items()}


def _check_shapes(got: dict, want: dict, what: str, fix: str) -> None:
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    if missing or extra:
        raise UserError(f"{what} does not match this configuration: missing {missing[:3]}, unexpected {extra[:3]}. "
                        f"{fix}")
    for k in want:
        if got[k] != want[k]:
            raise UserError(f"{what} does not match this configuration: {k} has shape {got[k]}, the configured "
                            f"network needs {want[k]}. {fix}")


def save(directory: str | Path, state, meta: dict, keep: int = 2) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    host = jax.device_get(state)
    blob = flax.serialization.to_bytes(host)
    steps = int(np.asarray(host.env_steps))
    name = f"step_{steps:012d}"
    atomic_write(directory / f"{name}.msgpack", blob)
    info = {"format": FORMAT, "sha256": hashlib.sha256(blob).hexdigest(), "env_steps": steps,
            "shapes": _shapes(host), **meta}
    atomic_write(directory / f"{name}.json", json.dumps(info, indent=1, default=str))
    atomic_write(directory / "latest", name)
    for old in sorted(directory.glob("step_*.msgpack"))[:-keep]:
        if old.stem != name:
            old.unlink(missing_ok=True)
            old.with_suffix(".json").unlink(missing_ok=True)
    return directory / f"{name}.msgpack"


def latest(directory: str | Path) -> Path | None:
    pointer = Path(directory) / "latest"
    if not pointer.is_file():
        return None
    return Path(directory) / f"{pointer.read_text().strip()}.msgpack"


def _read_meta(path: Path, fmt: str) -> dict:
    path = Path(path)
    meta_path = path.with_suffix(".json")
    if not path.is_file() or not meta_path.is_file():
        raise UserError(f"checkpoint {path} (with {meta_path.name}) not found: point at a step_*.msgpack file of a "
                        f"run's checkpoints folder or a policy folder")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"checkpoint metadata {meta_path} is not valid JSON ({e}): the file is damaged; use an "
                        f"earlier checkpoint") from None
    if meta.get("format") != fmt:
        raise UserError(f"{meta_path} has format {meta.get('format')!r}, expected {fmt!r}: not a file this version "
                        f"of bruce-rl wrote")
    return meta


def _read(path: Path, fmt: str) -> tuple[bytes, dict]:
    path = Path(path)
    meta = _read_meta(path, fmt)
    meta_path = path.with_suffix(".json")
    blob = path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
        raise UserError(f"checkpoint {path} is corrupt (its SHA-256 does not match {meta_path.name}): it was "
                        f"truncated or changed; resume from an earlier checkpoint or retrain")
    return blob, meta


def stored_shapes(path: str | Path) -> dict:
    """The parameter shapes a checkpoint holds, by their flattened names (from its ``.json``
    alone; ``load`` checks the file)."""
    return _read_meta(Path(path), FORMAT)["shapes"]


def load(path: str | Path, template) -> tuple[object, dict]:
    """Restore a TrainingState shaped like ``template`` (a fresh one built from the configuration)."""
    blob, meta = _read(Path(path), FORMAT)
    _check_shapes(meta["shapes"], _shapes(jax.device_get(template)), f"checkpoint {path}",
                  "Use the configuration the run was trained with (its config.json), or start a new run.")
    try:
        state = flax.serialization.from_bytes(jax.device_get(template), blob)
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"checkpoint {path} cannot be restored into this configuration: {e}") from None
    return state, meta


# ---------------------------------------------------------------------- policy files
def save_policy(directory: str | Path, normalizer, policy_params, meta: dict) -> Path:
    """``policy.msgpack`` (normaliser + policy network) and ``policy.json`` (config, provenance)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tree = {"normalizer": jax.device_get(normalizer), "policy": jax.device_get(policy_params)}
    blob = flax.serialization.to_bytes(tree)
    atomic_write(directory / "policy.msgpack", blob)
    info = {"format": POLICY_FORMAT, "sha256": hashlib.sha256(blob).hexdigest(), "shapes": _shapes(tree), **meta}
    atomic_write(directory / "policy.json", json.dumps(info, indent=1, default=str))
    return directory


def load_policy(path: str | Path):
    """``(network, (normalizer, policy_params), meta)`` of a policy folder (or its policy.msgpack)."""
    from bruce_rl.config_io import from_dict
    from bruce_rl.training import ppo
    from bruce_rl.training.config import PPOConfig

    path = Path(path)
    if path.is_dir():
        path = path / "policy.msgpack"
    blob, meta = _read(path, POLICY_FORMAT)
    cfg = from_dict(PPOConfig, meta["ppo"])
    network = ppo.make_networks(cfg, meta["observation_size"], meta["privileged_size"], meta["action_size"])
    learner_like = ppo.fresh_policy_tree(network, meta["observation_size"], meta["privileged_size"])
    _check_shapes(meta["shapes"], _shapes(learner_like), f"policy {path}",
                  "The file and its policy.json disagree: re-export the policy.")
    tree = flax.serialization.from_bytes(learner_like, blob)
    return network, (tree["normalizer"], tree["policy"]), meta
