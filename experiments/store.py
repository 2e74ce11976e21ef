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

A reader of finished results (:mod:`experiments.compare`) opens the directory with
``read_only=True``: nothing is written, created or moved; an unreadable last line is skipped in
memory, with a warning that the file is left as it is.

:class:`Staging` writes the outputs of a command that writes at the end all or nothing: each
under a temporary name beside its target, moved into place together when all are complete, and
removed if the run stops before (Ctrl-C, an error), so an interrupted run leaves no file and an
earlier run's outputs as they were.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import secrets
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from types import TracebackType
from typing import Any

from experiments.grid import (
    OPTIONAL_TASK_FIELDS,
    TASK_FIELDS,
    Grid,
    TaskKey,
    is_config_path,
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


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Run the block with Ctrl-C (SIGINT) held back, for the steps that must not stop halfway
    (moving finished outputs into place, removing temporaries). A Ctrl-C meanwhile is dropped,
    as if it had come after the block. Outside the main thread (which alone receives signals),
    or where SIGINT's handler was not set from Python, the block runs as it is."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is None):
        yield
        return
    previous = signal.signal(signal.SIGINT, lambda _signum, _frame: None)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class Staging:
    """Outputs written under temporary names beside their targets and moved into place together
    (see the module docstring)::

        with Staging() as stage:
            write_steps_csv(stage.file(out / "steps.csv"), rows)
            plot(stage.file(out / "errors.png"), summary, cfg)

    Leaving the block normally moves every output into place (:meth:`commit`); an exception
    (``KeyboardInterrupt`` included) removes the temporaries and the directories made for them
    (:meth:`discard`) and propagates. Both run with Ctrl-C held back
    (:func:`interrupts_deferred`).
    """

    PARTIAL = ".partial-"
    """Temporary names are ``.NAME.partial-XXXXXXXX`` (then the target's suffix), hidden."""

    def __init__(self) -> None:
        self._files: list[tuple[pathlib.Path, pathlib.Path]] = []
        self._gone: list[pathlib.Path] = []
        self._dirs: list[tuple[pathlib.Path, pathlib.Path, Callable[[str], bool]]] = []
        self._made: list[pathlib.Path] = []

    def __enter__(self) -> Staging:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is not None:
            self.discard()
            return
        try:
            self.commit()
        except BaseException:
            self.discard()
            raise

    def file(self, target: pathlib.Path) -> pathlib.Path:
        """A new empty temporary file beside ``target`` with its suffix (writers that take the
        format from the suffix work), moved to ``target`` by :meth:`commit`; its directory is
        made if needed."""
        target = pathlib.Path(target)
        with interrupts_deferred():
            self._make_dirs(target.parent)
            while True:
                tmp = target.with_name(f".{target.stem}{self.PARTIAL}{secrets.token_hex(4)}"
                                       f"{target.suffix}")
                try:
                    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                except FileExistsError:
                    continue
                self._files.append((tmp, target))
                return tmp

    def remove(self, target: pathlib.Path) -> None:
        """Remove ``target`` (if there is one) when the outputs are moved into place: an earlier
        run's output that this run does not write, which would otherwise sit beside its own."""
        self._gone.append(pathlib.Path(target))

    def directory(self, target: pathlib.Path, replaces: Callable[[str], bool]) -> pathlib.Path:
        """A new empty temporary directory beside directory ``target``, for its files. On
        :meth:`commit` it becomes ``target`` if there is none; else the files of ``target`` whose
        names ``replaces`` accepts (the earlier run's) are removed and the new files moved in,
        the other files left alone."""
        target = pathlib.Path(target)
        with interrupts_deferred():
            self._make_dirs(target.parent)
            while True:
                tmp = target.with_name(f".{target.name}{self.PARTIAL}{secrets.token_hex(4)}")
                try:
                    tmp.mkdir()
                except FileExistsError:
                    continue
                self._dirs.append((tmp, target, replaces))
                return tmp

    def _make_dirs(self, path: pathlib.Path) -> None:
        missing = []
        while not path.exists() and path.parent != path:
            missing.append(path)
            path = path.parent
        for d in reversed(missing):
            d.mkdir()
            self._made.append(d)

    def commit(self) -> None:
        """Move every staged output into place."""
        with interrupts_deferred():
            for tmp, target in self._files:
                os.replace(tmp, target)
            for gone in self._gone:
                gone.unlink(missing_ok=True)
            for tmp, target, replaces in self._dirs:
                if not target.exists():
                    os.rename(tmp, target)
                    continue
                for old in sorted(target.iterdir()):
                    if replaces(old.name) and old.is_file():
                        old.unlink()
                for new in sorted(tmp.iterdir()):
                    os.replace(new, target / new.name)
                tmp.rmdir()
            self._files, self._dirs, self._made, self._gone = [], [], [], []

    def discard(self) -> None:
        """Remove the temporaries that are left, and the directories made for them if empty."""
        with interrupts_deferred():
            for tmp, _ in self._files:
                with contextlib.suppress(OSError):
                    tmp.unlink(missing_ok=True)
            for tmp, _, _ in self._dirs:
                shutil.rmtree(tmp, ignore_errors=True)
            for d in reversed(self._made):
                with contextlib.suppress(OSError):
                    d.rmdir()
            self._files, self._dirs, self._made, self._gone = [], [], [], []


def _write_json(path: pathlib.Path, obj: Any, sort_keys: bool = False) -> None:
    """Write ``obj`` as indented JSON to ``path`` whole (a temporary file, then renamed)."""
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=sort_keys), encoding="utf-8")
    os.replace(tmp, path)


def input_files(grid: Grid) -> dict[str, pathlib.Path | None]:
    """The files of the user's whose content decides the grid's episodes, by role:
    ``"tracker PATH"`` for a tracker config file, ``"tracker module SPEC"`` for a module that
    registers trackers, ``"policy SPEC"`` for a learned policy's checkpoint (``learned``: the
    committed one). ``None``: the file cannot be found now."""
    out: dict[str, pathlib.Path | None] = {}
    for spec in grid.trackers:
        if is_config_path(spec):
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
    :param read_only: for a reader of finished results: nothing is written, created or moved
        (``grid.json`` must exist; ``inputs.json`` is compared if there is one, never written;
        an unreadable last line of ``episodes.jsonl`` is skipped in memory and logged, the file
        left as it is); :meth:`append` is refused.
    :raises StoreError: another grid, an unreadable (or, read-only, missing) ``grid.json``, a
        damaged or foreign ``episodes.jsonl``, or an input file changed since ``inputs.json``.
    """

    def __init__(self, out: pathlib.Path, grid: Grid, log: Log = print,
                 check_inputs: bool = True, read_only: bool = False) -> None:
        self.out = out
        self.path = out / "episodes.jsonl"
        self.grid_path = out / "grid.json"
        self.inputs_path = out / "inputs.json"
        self.grid = grid
        self.read_only = read_only
        if read_only:
            if not self.grid_path.is_file():
                raise StoreError(f"{out} is not a run directory (no {self.grid_path.name})")
        else:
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
        if self.read_only and not self.inputs_path.exists():
            return                    # nothing recorded to compare with; recording is a write
        if fresh or not self.inputs_path.exists():
            if not fresh and now:
                log(f"warning: {self.out} has no {self.inputs_path.name} (written by an earlier "
                    f"version): the files its episodes were run with were not recorded; "
                    f"recording them as they are now")
            _write_json(self.inputs_path, now, sort_keys=True)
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
            _write_json(self.grid_path, spec)
            return
        try:
            data = json.loads(self.grid_path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise StoreError(f"{self.grid_path} is not a readable grid ({exc}); move it away "
                             f"or use a new --out directory") from None
        try:
            old = Grid.recorded(data, source=str(self.grid_path)).to_dict()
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
                if i == last and self.read_only:
                    log(f"warning: the last line of {self.path} is incomplete or corrupt "
                        f"({exc}); skipped, and left in the file as it is (read only)")
                    break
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
        if self.read_only:
            raise StoreError(f"{self.path} was opened read-only; cannot append to it")
        key = task_key(rec)
        if key in self.records:
            return
        line = (json.dumps(rec, sort_keys=True) + "\n").encode()
        with open(self.path, "ab") as fh:
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())
        self.records[key] = rec
