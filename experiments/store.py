"""The output directory of a grid run: a resumable, append-only store of finished episodes.

``OUT/grid.json``
    The grid (:meth:`experiments.grid.Grid.to_dict`), written once. Reopening the directory with
    another grid is refused (results of two grids are never mixed); keys a newer version of
    :class:`~experiments.grid.Grid` added take their defaults, which is what the older run used.
``OUT/episodes.jsonl``
    One JSON record per finished episode (:mod:`experiments.runner`), each appended with a single
    write and fsynced, so a killed run loses only the episodes in flight.
``OUT/inputs.json``
    The SHA-256 of every file of the user's that the grid names (:func:`input_files`: tracker
    config files, the modules that register trackers, the learned policy's checkpoint), written
    with ``grid.json``. ``grid.json`` records those files by name only, so a tracker module edited
    between two runs with the same ``--out`` would otherwise resume, or report "0 to run", on
    episodes of its earlier version; reopening with any of them changed (or gone) is refused.

On reopening, :class:`EpisodeStore` reads the records back and decides:

* blank lines are skipped;
* the last non-blank line, if it cannot be read (a kill mid-write, with or without the newline),
  is moved to ``episodes.jsonl.corrupt`` (appended, never overwritten) and its episode runs again;
* an unreadable line before it, a duplicate episode, or an episode that is not part of the grid
  (or whose fields disagree with the grid's task) is a :class:`StoreError`: the file was damaged
  or mixed by hand, nothing is counted or changed, the user decides;
* an input file whose content differs from ``inputs.json`` is a :class:`StoreError` naming it (a
  directory written before ``inputs.json`` existed gets one, with a warning that its episodes'
  inputs were not recorded).

:func:`check_writable` tests an output directory (or the place it would be created) before
anything runs. That the recorded episodes come from an environment that still resets their seeds
to the same scenes is checked by the command line (:func:`experiments.runner.scene_mismatch`),
which needs the environment.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import tempfile
from collections.abc import Callable, Iterable
from typing import Any

from experiments.grid import (
    CONFIG_SUFFIXES,
    OPTIONAL_TASK_FIELDS,
    TASK_FIELDS,
    Grid,
    TaskKey,
    task_key,
)
from regrasp_env.config import ConfigError

Log = Callable[[str], None]


class StoreError(Exception):
    """An output directory that cannot be used as it is (the message names the file)."""


def check_writable(out: pathlib.Path, files: Iterable[str] = ()) -> None:
    """Check, without leaving anything behind, that results can be written to ``out``.

    ``out`` need not exist yet: then its nearest existing parent must be a writable directory.

    :param out: the output directory.
    :param files: names of files in ``out`` that will be written or appended to; those that exist
        already must be writable.
    :raises StoreError: naming the directory or file and the reason.
    """
    base = out
    while not base.exists():
        if base.parent == base:
            break
        base = base.parent
    if not base.is_dir():
        raise StoreError(f"output directory {out}: {base} exists and is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write_test_", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise StoreError(f"output directory {out}: cannot write in {base} "
                         f"({exc.strerror or exc})") from None
    if base == out:
        for name in files:
            path = out / name
            if path.exists():
                try:
                    with open(path, "ab"):
                        pass
                except OSError as exc:
                    raise StoreError(f"{path}: cannot write ({exc.strerror or exc})") from None


def input_files(grid: Grid) -> dict[str, pathlib.Path | None]:
    """The files of the user's whose content decides the grid's episodes, by role:
    ``"tracker PATH"`` for a tracker config file, ``"tracker module SPEC"`` for a module that
    registers trackers, ``"policy SPEC"`` for a learned policy's checkpoint (``learned``: the
    committed one). ``None``: the file cannot be found now."""
    out: dict[str, pathlib.Path | None] = {}
    for spec in grid.trackers:
        if str(spec).endswith(CONFIG_SUFFIXES):
            out[f"tracker {spec}"] = pathlib.Path(spec)
    if grid.tracker_modules:   # imported by the grid already: the registry's cached modules
        from trackers.registry import load_tracker_modules

        for spec, module in zip(grid.tracker_modules,
                                load_tracker_modules(grid.tracker_modules), strict=True):
            origin = getattr(module, "__file__", None)
            out[f"tracker module {spec}"] = None if origin is None else pathlib.Path(origin)
    if grid.policy.lower() != "scripted":
        from policies.learned import DEFAULT_CHECKPOINT, resolve_checkpoint

        try:
            ckpt = (DEFAULT_CHECKPOINT if grid.policy.lower() == "learned"
                    else resolve_checkpoint(grid.policy))
        except (OSError, ValueError):
            ckpt = None
        out[f"policy {grid.policy}"] = ckpt
    return out


def file_digest(path: pathlib.Path | None) -> str | None:
    """SHA-256 (hex) of a file's bytes; ``None`` when it is missing or unreadable."""
    if path is None:
        return None
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


class EpisodeStore:
    """``episodes.jsonl`` and ``grid.json`` in ``out`` (see the module docstring).

    :param out: the output directory (created if needed).
    :param grid: the grid this run evaluates.
    :param log: where warnings go (one line each).
    :param check_inputs: compare (or record) ``inputs.json`` (a run resuming); ``False`` for a
        reader of finished results, which may be read after their input files changed.
    :raises StoreError: another grid, an unreadable ``grid.json``, a damaged or foreign
        ``episodes.jsonl``, or an input file changed since ``inputs.json``.
    """

    def __init__(self, out: pathlib.Path, grid: Grid, log: Log = print,
                 check_inputs: bool = True) -> None:
        self.out = out
        self.path = out / "episodes.jsonl"
        self.grid_path = out / "grid.json"
        self.inputs_path = out / "inputs.json"
        self.grid = grid
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"output directory {out}: cannot create it "
                             f"({exc.strerror or exc})") from None
        fresh = not self.grid_path.exists()
        self._check_grid()
        if check_inputs:
            self._check_inputs(fresh, log)
        self.records: dict[TaskKey, dict[str, Any]] = {}
        self._load(log)

    def _check_inputs(self, fresh: bool, log: Log) -> None:
        files = input_files(self.grid)
        now = {role: file_digest(path) for role, path in files.items()}
        if fresh or not self.inputs_path.exists():
            if not fresh and now:
                log(f"warning: {self.out} has no {self.inputs_path.name} (written by an earlier "
                    f"version): the files its episodes were run with were not recorded; "
                    f"recording them as they are now")
            tmp = self.inputs_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(now, indent=2, sort_keys=True), encoding="utf-8")
            os.replace(tmp, self.inputs_path)
            return
        try:
            then = json.loads(self.inputs_path.read_text(encoding="utf-8"))
            if not isinstance(then, dict):
                raise ValueError("not a JSON object")
        except (ValueError, UnicodeDecodeError) as exc:
            raise StoreError(f"{self.inputs_path} is not readable ({exc}); move the directory "
                             f"away or use a new --out directory") from None
        for role, digest in sorted(now.items()):
            old = then.get(role)
            if digest == old:
                continue
            path = files[role]
            where = role if path is None or str(path) in role else f"{role} ({path})"
            state = ("cannot be read now" if digest is None
                     else f"has changed since (sha256 {str(old)[:12]} then, {digest[:12]} now)")
            raise StoreError(f"{self.out}: the episodes there were run with {where}, which "
                             f"{state}; resuming would mix two versions in one table: use a new "
                             f"--out directory, or delete this one")

    def _check_grid(self) -> None:
        spec = self.grid.to_dict()
        if not self.grid_path.exists():
            tmp = self.grid_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(spec, indent=2), encoding="utf-8")
            os.replace(tmp, self.grid_path)
            return
        try:
            data = json.loads(self.grid_path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise StoreError(f"{self.grid_path} is not a readable grid ({exc}); move it away "
                             f"or use a new --out directory") from None
        try:
            old = Grid.from_dict(data, source=str(self.grid_path)).to_dict()
        except ConfigError as exc:
            raise StoreError(f"{exc}; move it away or use a new --out directory") from None
        if old != spec:
            diff = {k: (old.get(k), spec.get(k)) for k in spec if old.get(k) != spec.get(k)}
            raise StoreError(f"{self.out} holds results of another grid; refusing to mix them "
                             f"(differences, existing vs requested: {diff}); use a new --out "
                             f"directory, or the same grid to resume")

    def _load(self, log: Log) -> None:
        if not self.path.exists():
            return
        tasks = {task_key(t): t for t in self.grid.tasks()}
        lines = self.path.read_bytes().split(b"\n")
        filled = [i for i, raw in enumerate(lines) if raw.strip()]
        last = filled[-1] if filled else -1
        offset = good_end = 0
        for i, raw in enumerate(lines):
            end = offset + len(raw) + 1  # just past this line's newline
            offset = end
            if not raw.strip():
                continue  # a blank line, or the empty rest after the final newline
            try:
                if i == len(lines) - 1:
                    raise ValueError("no trailing newline (write interrupted)")
                rec = json.loads(raw)
                key = task_key(rec)
                rec["success"]  # noqa: B018 (a record without an outcome is unreadable)
            except (ValueError, KeyError, TypeError) as exc:
                if i == last:
                    self._set_aside(raw, good_end, exc, log)
                    break
                raise StoreError(f"line {i + 1} of {self.path} is corrupt ({exc}); it is not "
                                 f"the last line, so the file was damaged: fix or remove "
                                 f"it") from None
            task = tasks.get(key)
            if task is None:
                raise StoreError(f"line {i + 1} of {self.path} holds episode {key}, which is "
                                 f"not part of the grid in {self.grid_path}; refusing to count "
                                 f"it: move that line out of the file")
            wrong = [k for k in TASK_FIELDS if k in rec and rec[k] != task[k]] + [
                k for k in OPTIONAL_TASK_FIELDS if rec.get(k) != task.get(k)]
            if wrong:
                raise StoreError(f"line {i + 1} of {self.path}: episode {key} disagrees with "
                                 f"the grid in {self.grid_path} on {wrong}; refusing to count "
                                 f"it: move that line out of the file")
            if key in self.records:
                raise StoreError(f"line {i + 1} of {self.path} duplicates episode {key}")
            self.records[key] = rec
            good_end = end

    def _set_aside(self, raw: bytes, good_end: int, exc: Exception, log: Log) -> None:
        """Move an interrupted last line to ``episodes.jsonl.corrupt`` and cut it off."""
        bad = self.path.with_suffix(".jsonl.corrupt")
        with open(bad, "ab") as fh:
            fh.write(raw + b"\n")
            fh.flush()
            os.fsync(fh.fileno())
        with open(self.path, "r+b") as fh:
            fh.truncate(good_end)
            fh.flush()
            os.fsync(fh.fileno())
        log(f"warning: the last line of {self.path} was incomplete or corrupt ({exc}); set "
            f"aside in {bad.name}; that episode will be run again")

    def append(self, rec: dict[str, Any]) -> None:
        """Append one finished episode (one write, fsynced); an episode already stored is
        ignored.

        :param rec: the episode's record (:func:`experiments.runner.run_task`).
        """
        key = task_key(rec)
        if key in self.records:
            return
        line = (json.dumps(rec, sort_keys=True) + "\n").encode()
        with open(self.path, "ab") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self.records[key] = rec
