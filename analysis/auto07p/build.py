"""Finding AUTO-07p, compiling an equation file against it, and running it.

AUTO's Python front end is not needed: an AUTO run is the user's equation file compiled
and linked against AUTO's Fortran objects (``$AUTO_DIR/lib/*.o``), then executed with
the constants file on standard input (exactly what AUTO's ``@r`` command does through
``cmds.make``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from .codegen import AutoProblem
from .settings import Auto07pError

#: Where Debian's ``auto-07p`` package puts AUTO (overridden by ``$AUTO_DIR``).
DEFAULT_AUTO_DIR = Path("/usr/lib/auto-07p")


def auto_directory() -> Path:
    """AUTO's installation directory: ``$AUTO_DIR`` if set, else Debian's ``/usr/lib/auto-07p``."""
    value = os.environ.get("AUTO_DIR")
    return Path(value) if value else DEFAULT_AUTO_DIR


def _fortran_compiler() -> str | None:
    return shutil.which(os.environ.get("FC", "gfortran"))


def _library_objects(directory: Path) -> list[Path]:
    return sorted((directory / "lib").glob("*.o"))


def auto07p_available() -> tuple[bool, str]:
    """Whether AUTO-07p can be run here, and why not when it cannot.

    Returns
    -------
    (bool, str)
        ``(True, description)`` when AUTO's Fortran objects and a Fortran compiler are
        found; else ``(False, reason)`` with what to install.
    """
    directory = auto_directory()
    objects = _library_objects(directory)
    if not any(o.name == "main.o" for o in objects):
        return False, (
            f"AUTO-07p library objects not found in {directory / 'lib'} "
            "(install the Debian package: apt-get install auto-07p gfortran, or set AUTO_DIR)"
        )
    compiler = _fortran_compiler()
    if compiler is None:
        return False, f"no Fortran compiler ({os.environ.get('FC', 'gfortran')}) on PATH (apt-get install gfortran)"
    return True, f"AUTO-07p in {directory} ({len(objects)} objects), compiler {compiler}"


def _run(command: list[str], cwd: Path, timeout: float, what: str, stdin: str | None = None) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    try:
        done = subprocess.run(
            command, cwd=cwd, input=stdin, capture_output=True, text=True, timeout=timeout, env=env, check=False
        )
    except subprocess.TimeoutExpired as error:
        raise Auto07pError(f"{what} timed out after {timeout:g} s: {' '.join(command)}") from error
    except OSError as error:
        raise Auto07pError(f"{what} could not start ({error}): {' '.join(command)}") from error
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-20:])
        raise Auto07pError(f"{what} failed (exit {done.returncode}) in {cwd}:\n{tail}")
    return done.stdout


def build(problem: AutoProblem, directory: Path, *, timeout: float = 60.0) -> Path:
    """Compile the equation file and link it with AUTO's objects; the executable's path.

    Raises
    ------
    Auto07pError
        AUTO or the compiler is missing, or compiling or linking fails (with its output).
    """
    require_auto07p()
    compiler = _fortran_compiler()
    assert compiler is not None  # auto07p_available checked it
    source = directory / f"{problem.name}.f90"
    source.write_text(problem.source)
    obj = directory / f"{problem.name}.o"
    exe = directory / f"{problem.name}.exe"
    flags = ["-O1", "-fopenmp", "-ffree-line-length-none"]
    _run([compiler, *flags, "-c", source.name, "-o", obj.name], directory, timeout, "compiling the AUTO equation file")
    objects = [str(o) for o in _library_objects(auto_directory())]
    _run([compiler, "-fopenmp", obj.name, *objects, "-o", exe.name], directory, timeout, "linking with AUTO-07p")
    return exe


def run_auto(exe: Path, constants: str, directory: Path, *, name: str, timeout: float) -> tuple[str, str]:
    """Run a built AUTO problem with ``constants`` in ``directory``; the texts of ``fort.7`` and ``fort.9``.

    Raises
    ------
    Auto07pError
        The run fails, times out, or writes no output.
    """
    directory.mkdir(exist_ok=True)
    (directory / f"c.{name}").write_text(constants)
    _run([str(exe)], directory, timeout, "the AUTO-07p run", stdin=constants)
    try:
        return (directory / "fort.7").read_text(), (directory / "fort.9").read_text()
    except FileNotFoundError as error:
        raise Auto07pError(f"AUTO wrote no {error.filename} in {directory}") from error


def require_auto07p() -> str:
    """The description of the AUTO-07p found here.

    Raises
    ------
    Auto07pError
        Naming what is missing (AUTO's objects or the Fortran compiler) and how to install it.
    """
    ok, reason = auto07p_available()
    if not ok:
        raise Auto07pError(f"the AUTO-07p engine cannot run: {reason}")
    return reason
