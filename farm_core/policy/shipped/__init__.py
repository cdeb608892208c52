"""Shipped policies: trained checkpoints that come with the package, named ``shipped:NAME``.

This folder holds one sub-folder per policy (``farm-grape``, ``farm-plant``, ``farm-screw``)::

    farm_core/policy/shipped/NAME/
        model.safetensors   the inference (EMA) weights, exactly as the checkpoint folder has them
        config.json         the checkpoint's config.json, plus "demonstrations" and "shipped" (below)
        training.json       optional: how it was trained (command, steps, time, held-out error, evaluation)

A shipped policy is used on machines that do not have the dataset it was trained on, so
:func:`ship_checkpoint` records in ``config.json`` what the evaluation would otherwise read from that
dataset (``"demonstrations"``: the task, the dataset step, the force and width sources, the camera size,
the gripper threshold and the force estimator, as :func:`farm_core.eval.demos.demo_context` derives
them); the evaluation falls back to them when the dataset is missing (W1 is then null with its reason).

``shipped:NAME`` is accepted wherever a checkpoint path is (:func:`farm_core.policy.checkpoint.resolve_checkpoint`,
and so ``load_policy``, ``read_config``, ``farm eval --checkpoint``); the server registers every shipped policy
as a checkpoint when it starts. Every function takes the folder of shipped policies as ``root`` (None: this
package folder, :data:`SHIPPED_DIR`).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from farm_core.errors import ConfigurationError, DataError
from farm_core.policy.checkpoint import CONFIG_NAME, MODEL_NAME

#: the folder of the policies that ship with the package (this package's folder)
SHIPPED_DIR = Path(__file__).resolve().parent
#: the prefix that names a shipped policy where a checkpoint path is expected
SHIPPED_PREFIX = "shipped:"
#: the policies the project ships (one FARM policy per simulated task)
EXPECTED_NAMES = ("farm-grape", "farm-plant", "farm-screw")
#: the most bytes one shipped policy may take (all its files together)
MAX_BYTES = 20 * 1024 * 1024
#: the optional record of how a shipped policy was trained
TRAINING_NAME = "training.json"

_NAME = re.compile(r"^[a-z0-9]+(-[a-z0-9]+)*$")


@dataclass(frozen=True)
class ShippedPolicy:
    """One shipped policy: ``ref`` is ``shipped:NAME``; ``size_bytes`` counts all its files."""

    name: str
    path: Path
    variant: str
    task: str | None
    size_bytes: int
    step: int
    training: dict[str, Any] | None

    @property
    def ref(self) -> str:
        return SHIPPED_PREFIX + self.name

    @property
    def title(self) -> str:
        """A display name: ``FARM grape (shipped)``."""
        words = self.name.split("-")
        head = words[0].upper() if words and words[0] == "farm" else (words[0] if words else self.name)
        return " ".join([head, *words[1:]]) + " (shipped)"


def _root(root: str | Path | None) -> Path:
    return SHIPPED_DIR if root is None else Path(root)


def check_name(name: str) -> str:
    """``name`` if it is a valid shipped-policy name (lower-case letters, digits and single hyphens)."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ConfigurationError(
            f"shipped policy name {name!r} is not valid: use lower-case letters, digits and hyphens (e.g. farm-grape)"
        )
    return name


def is_shipped_ref(path: str | Path) -> bool:
    """Whether ``path`` is a ``shipped:NAME`` reference rather than a folder."""
    return str(path).startswith(SHIPPED_PREFIX)


def _read_doc(folder: Path) -> dict[str, Any]:
    try:
        doc = json.loads((folder / CONFIG_NAME).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{folder / CONFIG_NAME} cannot be read ({err}): the shipped policy is corrupted") from err
    if not isinstance(doc, dict):
        raise DataError(f"{folder / CONFIG_NAME} is not a JSON object: the shipped policy is corrupted")
    return doc


def _is_policy_folder(folder: Path) -> bool:
    return folder.is_dir() and (folder / CONFIG_NAME).is_file() and (folder / MODEL_NAME).is_file()


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir() if p.is_file())


def _section(doc: dict[str, Any], key: str) -> dict[str, Any]:
    value = doc.get(key)
    return value if isinstance(value, dict) else {}


def _policy(folder: Path) -> ShippedPolicy:
    doc = _read_doc(folder)
    demos = _section(doc, "demonstrations")
    shipped = _section(doc, "shipped")
    training: dict[str, Any] | None = None
    if (folder / TRAINING_NAME).is_file():
        try:
            loaded = json.loads((folder / TRAINING_NAME).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise DataError(f"{folder / TRAINING_NAME} cannot be read ({err})") from err
        training = loaded if isinstance(loaded, dict) else None
    task = shipped.get("task") or demos.get("task")
    return ShippedPolicy(
        name=folder.name,
        path=folder,
        variant=str(doc.get("variant") or (doc.get("policy") or {}).get("variant") or ""),
        task=str(task) if task else None,
        size_bytes=_size(folder),
        step=int(doc.get("step", 0)),
        training=training,
    )


def list_shipped(root: str | Path | None = None) -> list[ShippedPolicy]:
    """The shipped policies under ``root`` (default :data:`SHIPPED_DIR`), by name; folders that are not
    policies (this package's own files, half-written temporary folders) are skipped."""
    base = _root(root)
    if not base.is_dir():
        return []
    out = []
    for folder in sorted(base.iterdir()):
        if _NAME.match(folder.name) and _is_policy_folder(folder):
            out.append(_policy(folder))
    return out


def shipped_names(root: str | Path | None = None) -> list[str]:
    return [p.name for p in list_shipped(root)]


def resolve_shipped(ref: str | Path, root: str | Path | None = None) -> Path:
    """The folder of ``shipped:NAME`` (or of a bare ``NAME``) under ``root``; an unknown name raises a
    :class:`DataError` that lists the shipped ones."""
    text = str(ref)
    name = text[len(SHIPPED_PREFIX) :] if text.startswith(SHIPPED_PREFIX) else text
    check_name(name)
    base = _root(root)
    folder = base / name
    if not _is_policy_folder(folder):
        names = shipped_names(base)
        known = ", ".join(SHIPPED_PREFIX + n for n in names) if names else f"none: {base} holds no policy yet"
        raise DataError(f"no shipped policy '{name}' (shipped: {known})")
    return folder


def get_shipped(name: str, root: str | Path | None = None) -> ShippedPolicy:
    """:class:`ShippedPolicy` of ``shipped:NAME`` or ``NAME``."""
    return _policy(resolve_shipped(name, root))


def demonstration_facts(dataset: str | Path) -> dict[str, Any]:
    """What :func:`farm_core.eval.demos.demo_context` derives from ``dataset`` that the evaluation's
    observation needs (the dataset's sync and build attributes, its episodes' camera size): stored with a
    shipped policy, read back by ``demo_context(..., recorded=...)`` where the dataset is missing."""
    from farm_core.eval.demos import demo_context

    ctx = demo_context(dataset)
    if ctx.source is None or not Path(ctx.source).exists():
        raise ConfigurationError(f"dataset {dataset} is not here: {ctx.reason}")
    return {
        "task": ctx.task,
        "dt_s": ctx.dt_s,
        "force_source": ctx.force_source,
        "width_source": ctx.width_source,
        "gripper_closed_below_m": ctx.gripper_closed_below_m,
        "camera_size": list(ctx.camera_size),
        "camera_zoom": ctx.camera_zoom,
        "force_estimator": ctx.force_estimator,
        "n_demos": len(ctx.forces),
        "dataset": str(dataset),
    }


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _too_large(what: str, size: int) -> ConfigurationError:
    return ConfigurationError(
        f"{what} is {size / 1e6:.1f} MB; a shipped policy may take at most {MAX_BYTES / 1e6:.1f} MB "
        f"({MAX_BYTES} bytes): train a smaller network (e.g. the cpu preset) to ship it"
    )


def _shipped_facts(src: Path, doc: dict[str, Any], task: str | None) -> dict[str, Any]:
    """The ``"demonstrations"`` a checkpoint at ``src`` (config ``doc``) ships with: what it already
    recorded, else :func:`demonstration_facts` of the dataset it names; ``task`` overrides the task."""
    recorded = doc.get("demonstrations")
    if isinstance(recorded, dict):
        facts = dict(recorded)
    elif doc.get("dataset"):
        facts = demonstration_facts(doc["dataset"])
    else:
        raise ConfigurationError(
            f"{src / CONFIG_NAME} names no training dataset: a shipped policy needs the dataset's facts "
            "(force and width source, camera size, dataset step) recorded at ship time"
        )
    if task is not None:
        facts["task"] = task
    return facts


def _write_in_place(base: Path, name: str, src_model: Path, config_text: str, training_text: str | None) -> Path:
    """Write ``base/name`` (the model copied from ``src_model``, the config, the training record when given)
    under a temporary name, synced, and rename it into place, an earlier one renamed away just before and
    put back if that fails; returns the folder."""
    base.mkdir(parents=True, exist_ok=True)
    final = base / name
    tmp = base / f".{name}.tmp-{uuid.uuid4().hex[:8]}"
    old = base / f".{name}.old-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        shutil.copyfile(src_model, tmp / MODEL_NAME)
        (tmp / CONFIG_NAME).write_text(config_text)
        if training_text is not None:
            (tmp / TRAINING_NAME).write_text(training_text)
        for p in tmp.iterdir():
            _fsync_file(p)
        _fsync_dir(tmp)
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not final.exists():
            with contextlib.suppress(OSError):
                os.replace(old, final)
        raise
    _fsync_dir(base)
    shutil.rmtree(old, ignore_errors=True)
    return final


def ship_checkpoint(
    checkpoint: str | Path,
    name: str,
    root: str | Path | None = None,
    record: dict[str, Any] | None = None,
    task: str | None = None,
) -> Path:
    """Copy the inference files of ``checkpoint`` (a checkpoint folder or a ``farm train`` output folder:
    its latest checkpoint) to ``ROOT/NAME`` and return that folder.

    Only ``model.safetensors`` and ``config.json`` are copied (never the optimiser state); ``config.json``
    gains ``"demonstrations"`` (:func:`demonstration_facts` of the dataset it names, or what it already
    recorded when it was shipped before) and ``"shipped"`` (name, task, source, time); ``record`` becomes
    ``training.json``. ``task`` overrides the dataset's task. The folder is written (and synced) under a
    temporary name and renamed into place: readers never see a half-written policy (a replaced one is
    renamed away just before; :func:`list_shipped` skips such dot-named folders).
    Refuses a name that is not ``[a-z0-9-]+``, a policy over :data:`MAX_BYTES`, and a checkpoint whose
    dataset is gone without recorded facts.
    """
    from farm_core.policy.checkpoint import read_config, resolve_checkpoint

    check_name(name)
    if is_shipped_ref(checkpoint):
        raise ConfigurationError(f"{checkpoint} is shipped already: pass the folder it was trained into")
    src = resolve_checkpoint(checkpoint)
    _, _, _, doc = read_config(src)  # validates format, policy config and stats
    model_size = (src / MODEL_NAME).stat().st_size
    if model_size > MAX_BYTES:
        raise _too_large(str(src / MODEL_NAME), model_size)
    facts = _shipped_facts(src, doc, task)
    doc = {
        **doc,
        "demonstrations": facts,
        "shipped": {
            "name": name,
            "task": facts.get("task"),
            "from": str(src.resolve()),
            "shipped_at": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    }
    config_text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    training_text = json.dumps(record, indent=2, allow_nan=False) + "\n" if record is not None else None
    total = model_size + len(config_text.encode()) + (len(training_text.encode()) if training_text else 0)
    if total > MAX_BYTES:
        raise _too_large(f"shipped policy '{name}' (model, config and training record)", total)
    return _write_in_place(_root(root), name, src / MODEL_NAME, config_text, training_text)


__all__ = [
    "EXPECTED_NAMES",
    "MAX_BYTES",
    "SHIPPED_DIR",
    "SHIPPED_PREFIX",
    "TRAINING_NAME",
    "ShippedPolicy",
    "check_name",
    "demonstration_facts",
    "get_shipped",
    "is_shipped_ref",
    "list_shipped",
    "resolve_shipped",
    "ship_checkpoint",
    "shipped_names",
]
