"""The run directory: held by one run at a time, its log put in place only once the run is running.

::

    with RunDirectory("runs/demo") as directory:      # the lock: a second run on it fails at once
        writer = RunLogWriter(directory.partial_log, record)   # run.mcap.partial
        ...                                            # the router, the workers, the first evaluations
        directory.promote_log()                        # fsync, then os.replace onto run.mcap
        directory.write_text("front.json", text)       # front.json.partial, fsync, os.replace

What it guarantees, for the files a user keeps (the log is the record of days of computing):

- **One run per directory.** :class:`RunDirectory` takes an exclusive ``fcntl.flock`` on
  ``DIR/.lock`` before anything in the directory is touched, and writes the holder (pid,
  host, start time, command) into it; a second run on the directory fails at once with a
  :class:`RunDirectoryBusy` naming that holder. The kernel drops the lock when its process
  ends, however it ends (a SIGKILLed run leaves no stale lock, only a stale description
  that the next holder overwrites). Child processes do not inherit it (Python opens
  descriptors non-inheritable, PEP 446). The description is best effort (a disk too full
  for it must not stop a resume): the lock alone is what excludes.
- **A run that never started leaves no directory behind.** A command whose run fails
  before it starts calls :meth:`RunDirectory.discard_unused`: a directory the holder
  created, holding nothing but the lock, is removed (with the parents it created).
- **A log is replaced only by a running run's log.** The run writes ``run.mcap.partial``
  and :meth:`RunDirectory.promote_log` renames it onto ``run.mcap`` (after an fsync, and
  the directory's after the rename), which the run does once its first evaluations are
  back (the router and the workers are up) and a resumed history is in the new file. If
  start-up fails (a busy port, no worker, Ctrl-C), :meth:`RunDirectory.discard_log`
  removes the partial file and the old ``run.mcap`` is untouched. The writer keeps
  writing to the renamed file (the same inode), so nothing is copied.
- **Other files are replaced atomically.** :meth:`RunDirectory.write_text` writes
  ``NAME.partial``, fsyncs and renames it over ``NAME``: an existing file is never
  truncated before its replacement is complete; on failure the partial file is removed.
- **A log is cut back, not left torn.** :meth:`RunDirectory.cut_log` truncates the log
  to a size it had at the end of a generation (after a failed write), so that it reads
  and resumes up to that generation exactly as a log killed there would.

The partial names are fixed (``run.mcap.partial``, ``front.json.partial``, ...): the lock
makes the holder their only writer, and a stale one left by a killed run is overwritten.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import shlex
import socket
import sys
import time
from pathlib import Path
from types import TracebackType

from ..errors import CrystalboxError

logger = logging.getLogger(__name__)

LOCK_NAME = ".lock"
_LOCK_ATTEMPTS = 20  # the lock file replaced under us this often in a row: give up
LOG_NAME = "run.mcap"
PARTIAL_SUFFIX = ".partial"


class RunDirectoryError(CrystalboxError):
    """A run directory cannot be used or written."""


class RunDirectoryBusy(RunDirectoryError):
    """Another run holds the directory's lock; the message names it."""


class OutputWriteError(RunDirectoryError):
    """Writing a file of the run directory failed (disk full, I/O error, file size limit).

    Attributes
    ----------
    path
        The file that could not be written (as the user knows it: ``run.mcap``, not its partial name).
    error
        The operating system's error.
    """

    def __init__(self, path: Path, error: OSError, consequence: str = "") -> None:
        self.path = Path(path)
        self.error = error
        self.consequence = consequence
        reason = error.strerror or str(error) or type(error).__name__
        super().__init__(f"cannot write {self.path}: {reason}" + (f"; {consequence}" if consequence else ""))

    def explained(self, consequence: str) -> OutputWriteError:
        """The same failure with what it means for the run and how to go on."""
        return OutputWriteError(self.path, self.error, consequence)


def resume_command(log: Path, out_dir: Path) -> str:
    """The command that continues the run logged at ``log`` into ``out_dir``."""
    return f"crystalbox run --resume {shlex.quote(str(log))} --out {shlex.quote(str(out_dir))}"


def _sync_directory(path: Path) -> None:
    """fsync a directory, so that a rename in it survives a power cut (best effort where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as error:  # some file systems refuse fsync on a directory; the rename itself is done
        logger.debug("fsync of %s: %s", path, error)
    finally:
        os.close(fd)


def sync_file(path: Path) -> None:
    """fsync the file at ``path`` (its data as written so far by any descriptor of this process)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class RunDirectory:
    """A run directory held by this process for one run (a context manager).

    Parameters
    ----------
    path
        The directory (created with its parents).

    Raises
    ------
    RunDirectoryBusy
        From ``__enter__``, if another run holds the directory.
    OSError
        If the directory or its lock file cannot be created (a lock that cannot describe
        its holder, on a full disk, is only a warning).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock_fd: int | None = None
        self.promoted = False
        self.created: tuple[Path, ...] = ()  # directories __enter__ created: the run directory, missing parents

    # ------------------------------------------------------------------ the lock

    @property
    def lock_path(self) -> Path:
        return self.path / LOCK_NAME

    @property
    def locked(self) -> bool:
        return self._lock_fd is not None

    def __enter__(self) -> RunDirectory:
        if self._lock_fd is not None:
            raise RuntimeError(f"{self.path} is already held by this RunDirectory")
        missing = [self.path, *self.path.parents]
        missing = missing[:next((i for i, p in enumerate(missing) if p.exists()), len(missing))]
        for _ in range(_LOCK_ATTEMPTS):
            self.path.mkdir(parents=True, exist_ok=True)
            fd = self._locked_fd()
            if fd is not None:
                break
        else:  # a holder removing the directory each time we open its lock: not a case that arises
            raise RunDirectoryError(f"cannot lock {self.lock_path}: it is removed as fast as it is created")
        self.created = tuple(p for p in missing if p.is_dir())
        self._describe(fd)
        self._lock_fd = fd
        return self

    def _locked_fd(self) -> int | None:
        """The lock file open and flocked; None if it was removed between the open and the lock (try again).

        A holder whose run never started removes the directory it created
        (:meth:`discard_unused`) while it still holds the lock: whoever opened the old file
        and waited for it holds a lock on a file nobody else can find, so it checks that
        its file is still the one at the path.
        """
        # Opened without O_TRUNC: the holder's description must survive a failed attempt.
        try:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except FileNotFoundError:  # the directory was removed under us
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._holder(fd)
            os.close(fd)
            raise RunDirectoryBusy(f"the run directory {self.path} is in use by {holder} (lock {self.lock_path}); "
                                   f"wait for that run to end or choose another --out") from None
        except BaseException:
            os.close(fd)
            raise
        try:
            found = os.stat(self.lock_path)
        except FileNotFoundError:
            found = None
        held = os.fstat(fd)
        if found is None or (found.st_dev, found.st_ino) != (held.st_dev, held.st_ino):
            os.close(fd)
            return None
        return fd

    def _describe(self, fd: int) -> None:
        """Write the holder's description into the lock (best effort: the lock is what excludes)."""
        description = {"pid": os.getpid(), "host": socket.gethostname(),
                       "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                       "command": " ".join(shlex.quote(a) for a in sys.argv)[:1000]}
        text = (json.dumps(description) + "\n").encode("utf-8")
        try:
            os.pwrite(fd, text, 0)
            os.ftruncate(fd, len(text))  # the end of a longer stale description
        except OSError as error:
            # A nearly full disk must not stop the run (a resume, say): the lock still excludes
            # a second run, whose message then cannot name this one (nor a stale holder).
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            logger.warning("cannot describe this run in %s (%s): the directory is held all the same, but a second "
                           "run on it will not be told which run holds it", self.lock_path,
                           error.strerror or error)

    @staticmethod
    def _holder(fd: int) -> str:
        """The lock holder as its description says (read leniently: it is only for the message)."""
        try:
            text = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            found = json.loads(text)
            return (f"the run of pid {int(found['pid'])} on {str(found['host'])[:100]}, "
                    f"started {str(found['started'])[:40]}")
        except (OSError, ValueError, KeyError, TypeError):
            return "another run (it has not described itself yet)"

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        fd, self._lock_fd = self._lock_fd, None
        if fd is None:
            return
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)  # no holder any more; the file stays (see discard_unused for when it goes)
        os.close(fd)  # releases the flock

    def discard_unused(self) -> bool:
        """Remove the directory this holder created, if nothing but its lock is in it (a run that never started).

        For a command that failed before its run started (a resume refused, a port in use):
        ``--out DIR`` did not exist, and it must not be left behind, empty. Only what
        :meth:`__enter__` created goes (the directory and the parents it made), and only
        when it holds no file but the lock (empty directories apart): a worker log, a
        run log, anything else keeps all of it. The lock file is removed while it is still
        held (a run waiting for it sees it gone and takes a new one, :meth:`_locked_fd`).

        Returns
        -------
        bool
            Whether the directory was removed.
        """
        self._check_held()
        if self.path not in self.created:
            return False
        inside = sorted(self.path.rglob("*"), key=lambda p: len(p.parts), reverse=True)
        if any(p != self.lock_path and not (p.is_dir() and not p.is_symlink()) for p in inside):
            return False
        try:
            self.lock_path.unlink()
            for directory in [p for p in inside if p != self.lock_path] + list(self.created):
                directory.rmdir()  # deepest first; fails (and stops) if anything appeared in it meanwhile
        except OSError as error:
            logger.debug("leaving %s: %s", self.path, error)
            return not self.path.exists()
        logger.info("removed %s: the run never started and nothing was written to it", self.path)
        return True

    # ------------------------------------------------------------------ the log

    @property
    def log(self) -> Path:
        """``run.mcap``: where the log is once promoted."""
        return self.path / LOG_NAME

    @property
    def partial_log(self) -> Path:
        """``run.mcap.partial``: where the log is written until it is promoted."""
        return self.path / (LOG_NAME + PARTIAL_SUFFIX)

    @property
    def current_log(self) -> Path:
        """The log's file now: :attr:`log` once promoted, :attr:`partial_log` before."""
        return self.log if self.promoted else self.partial_log

    def promote_log(self) -> None:
        """Put the partial log in place of ``run.mcap`` (fsync, rename, fsync the directory); idempotent.

        Raises
        ------
        OSError
            If the fsync or the rename fails (``run.mcap`` is then unchanged).
        """
        self._check_held()
        if self.promoted:
            return
        sync_file(self.partial_log)
        os.replace(self.partial_log, self.log)
        self.promoted = True
        _sync_directory(self.path)
        logger.info("run log in place: %s", self.log)

    def discard_log(self) -> None:
        """Remove the partial log of a run that never got going (``run.mcap`` stays as it was)."""
        if not self.promoted:
            with contextlib.suppress(FileNotFoundError):
                self.partial_log.unlink()

    def cut_log(self, size: int) -> None:
        """Truncate the log to ``size`` bytes, a size it had at the end of a generation (after a failed write).

        Best effort: a failure is logged, the log is left as it is (a torn tail reads as a cut-short file).
        """
        try:
            if self.current_log.stat().st_size > size:
                os.truncate(self.current_log, size)
                logger.info("%s cut back to %d bytes, the end of its last complete generation",
                            self.current_log, size)
        except OSError as error:
            logger.warning("cannot cut %s back to its last complete generation: %s", self.current_log, error)

    # ------------------------------------------------------------------ other files

    def write_text(self, name: str, text: str) -> Path:
        """Replace ``DIR/name`` with ``text`` atomically: ``name.partial``, fsync, rename.

        Raises
        ------
        OSError
            If any step fails; ``DIR/name`` is then unchanged and the partial file removed.
            The error's ``filename`` is ``DIR/name``.
        """
        self._check_held()
        path = self.path / name
        partial = self.path / (name + PARTIAL_SUFFIX)
        try:
            with open(partial, "w", encoding="utf-8") as stream:
                stream.write(text)
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(partial, path)
        except OSError as error:
            with contextlib.suppress(OSError):
                partial.unlink()
            raise OSError(error.errno, error.strerror or str(error), str(path)) from error
        _sync_directory(self.path)
        return path

    def _check_held(self) -> None:
        if self._lock_fd is None:
            raise RuntimeError(f"{self.path} is not held: use the RunDirectory as a context manager")


__all__ = ["LOCK_NAME", "LOG_NAME", "OutputWriteError", "PARTIAL_SUFFIX", "RunDirectory", "RunDirectoryBusy",
           "RunDirectoryError", "resume_command", "sync_file"]
