"""DUET checkpoints: our own format, where training leaves them, and VLN-DUET's own files.

Our file (``torch.save``, loadable with ``weights_only=True``) is a dict:
``format`` (``FORMAT``), ``model_config`` (``ModelConfig`` as a dict), ``state_dict``,
``provenance`` (train config, world data version, code version, features, seed, epoch, metrics;
or the imported file and its sha256). ``harness train duet`` writes them under
``<cache root>/checkpoints/duet/<config>-<hash>/`` (``selected.pt``: the model selection's pick;
``last.pt``: the per-epoch state that resumes a killed run, optimiser included).

``import_duet`` reads a checkpoint saved by VLN-DUET's trainer (``agent_base.save``:
``{'vln_bert': {'epoch', 'state_dict', 'optimizer'}, 'critic': {...}}``, whose state-dict keys
carry the ``vln_bert.`` prefix of its ``VLNBert`` wrapper, and ``module.`` when trained with
DDP) into a ``DuetModel``: every tensor must match a parameter by name and shape; the
NOT-FOUND head is the only part allowed to be missing (it is new, initialised from the seed);
any other missing, unexpected or mis-shaped key fails the import, naming every one.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from agents.duet.config import ModelConfig, model_config
from agents.duet.model import DuetModel
from harness.core.errors import HarnessError
from harness.core.paths import checkpoints_dir

FORMAT = "vln-nf-duet/1"
#: Parameters VLN-DUET has no counterpart for (the NOT-FOUND class).
NEW_PREFIXES = ("not_found_head.",)
WRAPPER_PREFIXES = ("module.", "vln_bert.")


class CheckpointError(HarnessError):
    """A checkpoint cannot be read or does not fit the model."""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_sha256(path: str | Path) -> str:
    """sha256 of a checkpoint's model: its config and every tensor (name, dtype, shape, bytes),
    not the file, whose provenance names the machine's paths and the code version. Two files
    of the same model give the same hash; a retrained model gives another."""

    return checkpoint_facts(path)["weights"]


def trained_targets(provenance: Mapping[str, Any]) -> str | None:
    """The targets a checkpoint was trained on, as its provenance says (None: not said, an
    imported VLN-DUET model)."""
    train = provenance.get("train_config")
    targets = provenance.get("targets", train.get("targets") if isinstance(train, dict)
                             else None)
    return None if targets is None else str(targets)


def checkpoint_facts(path: str | Path) -> dict[str, Any]:
    """What a run needs to know of a checkpoint before it runs: ``weights``
    (``weights_sha256``) and ``targets`` (``trained_targets``), from one read of the file."""
    raw = _load_file(path)
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint")
    from harness.core.canonical import canonical_json

    h = hashlib.sha256(canonical_json(raw["model_config"]).encode())
    for name in sorted(raw["state_dict"]):
        t = raw["state_dict"][name].detach().cpu().contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update((t.float() if t.dtype == torch.bfloat16 else t).numpy().tobytes())
    return {"weights": h.hexdigest(), "targets": trained_targets(raw.get("provenance") or {})}


def atomic_save(obj: Any, path: Path) -> None:
    """torch.save to a temporary file beside ``path``, then rename (a kill leaves the old
    file or the new one, never half of one). The temporary is ``.<name>.tmp-<pid>``, so the
    next save removes one a killed process left (``harness.core.tempfiles``)."""
    from harness.core.tempfiles import clean_stale, remove, temp_path

    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path.parent, path.name)
    tmp = temp_path(path)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        remove(tmp)


def save_checkpoint(path: str | Path, model: DuetModel, provenance: Mapping[str, Any],
                    **extra: Any) -> Path:
    p = Path(path)
    atomic_save({"format": FORMAT, "model_config": model.config.to_dict(),
                 "state_dict": model.state_dict(), "provenance": dict(provenance), **extra}, p)
    return p


def _load_file(path: str | Path) -> Any:
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # a damaged or foreign pickle
        # First line only: torch's unpickling errors run to a page of advice.
        raise CheckpointError(f"{p}: not a readable torch checkpoint ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A checkpoint read back: the model (eval mode), its provenance and the file's hash."""

    model: DuetModel
    provenance: dict[str, Any]
    path: Path
    sha256: str
    raw: dict[str, Any] = field(repr=False, default_factory=dict)


def load_checkpoint(path: str | Path) -> LoadedCheckpoint:
    """Read one of our checkpoints into a ``DuetModel`` (strict: every key must match)."""
    raw = _load_file(path)
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        hint = (" (a VLN-DUET checkpoint? convert it with `harness duet import FILE --out "
                "CKPT`)" if isinstance(raw, dict) and "vln_bert" in raw else "")
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint{hint}")
    model = DuetModel(ModelConfig.from_dict(raw["model_config"]))
    try:
        model.load_state_dict(raw["state_dict"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: state dict does not fit its model config: {e}") from None
    model.eval()
    return LoadedCheckpoint(model=model, provenance=dict(raw.get("provenance", {})),
                            path=Path(path), sha256=file_sha256(path), raw=raw)


# ---- where training leaves checkpoints ------------------------------------------------------


def checkpoints_root(cache_dir: str | Path | None = None) -> Path:
    return checkpoints_dir(cache_dir) / "duet"


def find_selected(train_config: str, cache_dir: str | Path | None = None,
                  train_command: str = "harness train duet", *,
                  root: Path | None = None) -> Path:
    """The ``selected.pt`` that ``harness train duet --config NAME`` left under the cache root
    (or under ``root``, the agent's ``<checkpoints>/duet``; the newest when several trainings
    of that config exist); a clear error when none."""
    root = root if root is not None else checkpoints_root(cache_dir)
    found = sorted(root.glob(f"{train_config}-*/selected.pt"),
                   key=lambda p: (p.stat().st_mtime_ns, str(p)))
    if not found:
        raise CheckpointError(
            f"no trained DUET checkpoint for config {train_config!r} under {root}: train one "
            f"with `{train_command} --config {train_config} --split train` (same --cache-dir), "
            "or pass --set checkpoint=PATH")
    return found[-1]


# ---- VLN-DUET's own checkpoints -------------------------------------------------------------


@dataclass(frozen=True)
class ImportReport:
    """How a VLN-DUET state dict mapped onto ours (key lists sorted)."""

    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]
    mismatched: tuple[str, ...]  # "key: theirs (shape) vs ours (shape)"
    new: tuple[str, ...]
    epoch: int | None = None

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self) -> str:
        return (f"loaded {len(self.loaded)}, missing {len(self.missing)}, unexpected "
                f"{len(self.unexpected)}, shape mismatches {len(self.mismatched)}, newly "
                f"initialised {len(self.new)} ({', '.join(self.new) or 'none'})")

    def errors(self) -> str:
        lines = [f"missing: {k}" for k in self.missing]
        lines += [f"unexpected: {k}" for k in self.unexpected]
        lines += [f"shape mismatch: {k}" for k in self.mismatched]
        return "\n  ".join(lines)


def duet_state_dict(raw: Any) -> tuple[dict[str, torch.Tensor], int | None]:
    """The navigation model's tensors of a VLN-DUET file with the wrapper prefixes removed."""
    epoch = None
    if isinstance(raw, dict) and isinstance(raw.get("vln_bert"), dict) \
            and "state_dict" in raw["vln_bert"]:
        epoch = raw["vln_bert"].get("epoch")
        sd = raw["vln_bert"]["state_dict"]
    elif isinstance(raw, dict) and raw and all(isinstance(v, torch.Tensor) for v in raw.values()):
        sd = raw  # a bare state dict
    else:
        raise CheckpointError("not a VLN-DUET checkpoint: expected {'vln_bert': {'state_dict': "
                              "...}, ...} (agent_base.save) or a bare state dict")
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        name = k
        for pre in WRAPPER_PREFIXES:
            if name.startswith(pre):
                name = name[len(pre):]
        if name in out:
            raise CheckpointError(f"two keys map to {name!r} after removing the wrapper "
                                  "prefixes")
        out[name] = v
    return out, int(epoch) if isinstance(epoch, int) else None


def map_duet_keys(theirs: Mapping[str, torch.Tensor], ours: Mapping[str, torch.Tensor],
                  epoch: int | None = None) -> ImportReport:
    """Match their tensors to ours by name and shape (no renaming: the trees are the same)."""
    loaded, mismatched = [], []
    for k, v in theirs.items():
        if k in ours:
            if tuple(v.shape) == tuple(ours[k].shape):
                loaded.append(k)
            else:
                mismatched.append(f"{k}: {tuple(v.shape)} vs ours {tuple(ours[k].shape)}")
    absent = [k for k in ours if k not in theirs]
    new = [k for k in absent if k.startswith(NEW_PREFIXES)]
    missing = [k for k in absent if not k.startswith(NEW_PREFIXES)]
    unexpected = [k for k in theirs if k not in ours]
    return ImportReport(tuple(sorted(loaded)), tuple(sorted(missing)), tuple(sorted(unexpected)),
                        tuple(sorted(mismatched)), tuple(sorted(new)), epoch)


def import_duet(src: str | Path, out: str | Path, model: str = "reverie-base",
                seed: int = 0) -> ImportReport:
    """Convert VLN-DUET checkpoint ``src`` into our checkpoint ``out`` with model config
    ``model``; raises ``CheckpointError`` naming every key that does not match."""
    raw = _load_file(src)
    try:
        theirs, epoch = duet_state_dict(raw)
    except CheckpointError as e:
        raise CheckpointError(f"{src}: {e}") from None
    cfg = model_config(model)
    with torch.device("meta"):  # shapes only: a mismatch is reported without building weights
        probe = DuetModel(cfg)
    report = map_duet_keys(theirs, probe.state_dict(), epoch)
    if not report.ok:
        raise CheckpointError(f"{src} does not fit DUET config {model!r}: {report.summary()}\n"
                              f"  {report.errors()}")
    torch.manual_seed(seed)  # the new NOT-FOUND head's initial weights
    net = DuetModel(cfg)
    net.load_state_dict(theirs, strict=False)
    provenance = {"imported_from": str(Path(src).resolve()), "sha256": file_sha256(src),
                  "duet_epoch": epoch, "model": model, "new_parameters": list(report.new),
                  "new_init_seed": seed, "loaded": len(report.loaded)}
    save_checkpoint(out, net, provenance)
    return report
