"""A run folder's checkpoints: the RNG states they carry, ``last.pt``, the periodic ones and
their pruning. The file format (every key), reading and rebuilding a model are
:mod:`msapr.model.checkpoint`, below training and evaluation alike.

``RUN/last.pt`` is always the newest checkpoint; ``RUN/step-NNNNNNN.pt`` are the periodic ones
(the newest ``train.keep_checkpoints`` kept); ``RUN/best.pt`` the best by validation score. A
recipe of several stages keeps these per stage in ``RUN/stage-<name>/`` and ``RUN/last.pt``
the newest of all (``RUN/best.pt`` the final stage's best): :class:`RunFolder`.

``RUN/.lock`` (:func:`run_lock`) is held by the one `train` writing the run; at its start it
removes the temporary files (``.<name>.tmp-<pid>``) that killed writes of an earlier
process left in the run's folders (:func:`remove_stale_temps`).
"""

from __future__ import annotations

import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from msapr.model.checkpoint import read_checkpoint, save_checkpoint
from msapr.storage import atomic
from msapr.storage.lock import FolderLock, FolderLockedError

PERIODIC = re.compile(r"^step-(\d{7})\.pt$")

# ----------------------------------------------------------------------------- RNG state


def capture_rng() -> dict[str, Any]:
    """This process's torch, CUDA, numpy and Python RNG states as tensors and ints."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 (the global one)
    version, py_state, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": int(version),
            "state": torch.tensor(py_state, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
    }


def restore_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        cuda = state["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"],  # noqa: NPY002
                         n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss_next"]))


# ----------------------------------------------------------------------------- files


class RunLockedError(FolderLockedError):
    """Another `msapr train` is writing the same run folder."""


def run_lock(run_dir: Path) -> FolderLock:
    """The exclusive right to write ``run_dir`` (made if needed, removed again if a refused
    or failed start leaves it empty)."""
    run_dir = Path(run_dir)

    def busy(holder: str) -> str:
        return (f"--out {run_dir}: another `msapr train` is writing this run ({holder}); two "
                "runs in one folder would interleave metrics.jsonl and race for best.pt. Wait "
                "for it to finish (then --resume), or choose another --out")

    return FolderLock(run_dir, busy, error=RunLockedError, create=True)


def remove_stale_temps(run_dir: Path) -> list[Path]:
    """Delete the temporary files that interrupted writes left in the run folder and its
    stage folders (only the run's lock holder may call this: no write of the run is in
    progress then). Returns what was deleted."""
    run_dir = Path(run_dir)
    folders = [run_dir] + (sorted(p for p in run_dir.glob("stage-*") if p.is_dir())
                           if run_dir.is_dir() else [])
    removed = []
    for folder in folders:
        for p in atomic.temp_files(folder):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def periodic_name(step: int) -> str:
    return f"step-{step:07d}.pt"


def write(run_dir: Path, ckpt: dict[str, Any], *, periodic: bool, keep: int) -> Path:
    """Write ``ckpt`` as ``RUN/last.pt`` (and as ``RUN/step-NNNNNNN.pt`` when ``periodic``).

    Periodic files beyond the newest ``keep`` are deleted (``keep <= 0`` keeps none besides
    ``last.pt``). ``last.pt`` is written first and the periodic file is a link to it, so a
    process killed at any moment leaves ``last.pt`` the newest complete checkpoint (at worst
    without its periodic twin). Returns the path of ``last.pt``.
    """
    run_dir = Path(run_dir)
    last = run_dir / "last.pt"
    save_checkpoint(ckpt, last)
    if periodic and keep > 0:
        atomic.link(last, run_dir / periodic_name(int(ckpt["step"])))
        prune(run_dir, keep)
    return last


def prune(run_dir: Path, keep: int) -> None:
    """Delete all but the newest ``keep`` periodic checkpoints."""
    found = sorted((int(m.group(1)), p) for p in Path(run_dir).iterdir()
                   if (m := PERIODIC.match(p.name)))
    for _, p in found[: max(len(found) - keep, 0)]:
        p.unlink(missing_ok=True)


class RunFolder:
    """Where a run of ``stages`` stages writes its checkpoints: ``out`` itself for one stage,
    ``out/stage-<name>/`` for each of several, with ``out/last.pt`` always the newest."""

    def __init__(self, out: Path, stages: int):
        self.out, self.stages = Path(out), stages
        self.last = self.out / "last.pt"

    @property
    def multi(self) -> bool:
        return self.stages > 1

    def stage_dir(self, name: str) -> Path:
        return self.out / f"stage-{name}" if self.multi else self.out

    def save(self, ckpt: dict[str, Any], *, stage: tuple[int, str], keep: int, periodic: bool,
             best: bool) -> None:
        """Write a stage's checkpoints (``stage``: its index and name): ``last.pt`` and a
        periodic one when ``periodic``, ``best.pt`` when ``best``; a full disk names the
        run's newest complete checkpoint."""
        try:
            self._write(ckpt, stage, keep=keep, periodic=periodic, best=best)
        except atomic.DiskFullError as e:
            kept = (f"{self.last} (step {read_checkpoint(self.last)['step']}) is the run's "
                    "newest complete checkpoint: continue with --resume once there is room"
                    if self.last.exists() else "no checkpoint of this run was written yet")
            raise atomic.DiskFullError(f"{e}. {kept}") from None

    def _write(self, ckpt: dict[str, Any], stage: tuple[int, str], *, keep: int,
               periodic: bool, best: bool) -> None:
        stage_dir = self.stage_dir(stage[1])
        if periodic:
            stage_last = write(stage_dir, ckpt, periodic=True, keep=keep)
            if stage_last != self.last:
                atomic.link(stage_last, self.last)
        if best:
            if periodic:
                atomic.link(stage_dir / "last.pt", stage_dir / "best.pt")
            else:
                save_checkpoint(ckpt, stage_dir / "best.pt")
            if self.multi and stage[0] == self.stages - 1:
                atomic.link(stage_dir / "best.pt", self.out / "best.pt")
