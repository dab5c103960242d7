"""Compiled NLPs: C code of a solver's functions, built with the machine's C compiler once
and shared on disk by every process of the machine.

The key of a compiled library is the SHA-256 of everything its machine code depends on:
the generated C code, the CasADi version (the code calls CasADi's runtime conventions, and
the plugin loads it by them), the compiler's identity (its ``--version`` output), the
compiler flags and the platform. So a CasADi upgrade, another compiler or other flags give
another file, and a stale library is never loaded.

Concurrency and integrity. Processes that start at once may want the same library. Each
takes an exclusive ``fcntl`` lock on ``<key>.lock`` before it builds (the others wait on it
and then find the library), builds in a private temporary directory inside the cache and
moves the finished ``.so`` into place with ``os.replace``, then its manifest
``<key>.json`` (the key and the SHA-256 of the library's bytes), also with ``os.replace``.
A library is loaded only after its bytes hash to the manifest's digest, so a partial,
corrupt or foreign file at that name is rebuilt, never loaded; the lock only saves the
duplicate compile, correctness rests on the renames and the digest (so a file system
without ``flock`` stays correct).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import casadi as ca

from ocptune.mpc.errors import CompilationError

__all__ = [
    "JIT_FLAGS",
    "UNCOMPILED_REASONS",
    "BuildInfo",
    "Compiler",
    "compiled_library",
    "find_compiler",
]

logger = logging.getLogger("ocptune.mpc.solvers")
#: first-use compiles, ``extra={"jit_event": "start" | "done", ...}``: the CLI's progress
#: line listens here
progress_logger = logging.getLogger("ocptune.mpc.jit")

#: compiler flags of a compiled NLP (part of the cache key). -O1, not -O2: the bare FATROP
#: call on the OOS model is 0.77× (ms_euler baseline) and 0.89× (LGR-LOC* N_l = 2) the
#: uncompiled one at -O1, 0.75× and 0.89× at -O2 (-O0: 0.85×, 0.91×), while gcc takes
#: 6.9 s instead of 10.0 s and 2.1 s instead of 3.6 s (``python bench/decisions.py jit``,
#: 299 warm solves interleaved, shared 2-core machine, 2026-12-15); on the largest NLP of
#: the tuner's space (LGR-LOC* N_l = 4, N_int = 5, 369 variables) 9 s instead of 29 s (gcc
#: alone, machine idle). A first use is paid inside a trial's time limit.
JIT_FLAGS: tuple[str, ...] = ("-O1", "-shared", "-fPIC")
#: a compile that takes longer is stuck
_COMPILE_TIMEOUT = 600.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class Compiler:
    """A working C compiler: the command that runs it and who it is.

    Attributes
    ----------
    command : tuple of str
        The argument vector prefix (``$CC`` split like a shell, or the ``gcc``/``cc`` found
        on ``PATH``).
    version : str
        Its ``--version`` output, whole (part of the cache key).
    """

    command: tuple[str, ...]
    version: str

    @property
    def identity(self) -> str:
        """The first line of ``--version``, e.g. ``gcc (Debian 12.2.0-14) 12.2.0``."""
        return self.version.strip().splitlines()[0] if self.version.strip() else self.command[0]


#: found compilers per (``$CC``, ``$PATH``): looked up once per process and environment
_COMPILERS: dict[tuple[str | None, str | None], tuple[Compiler | None, str]] = {}


def find_compiler() -> tuple[Compiler | None, str]:
    """The C compiler of this process: ``$CC`` if set, else ``gcc`` or ``cc`` on ``PATH``.

    Probed once per process (per value of ``CC`` and ``PATH``) by running ``--version``.

    Returns
    -------
    compiler : Compiler or None
        None when there is none that runs.
    reason : str
        Why there is none (empty when found).
    """
    env_key = (os.environ.get("CC"), os.environ.get("PATH"))
    if env_key not in _COMPILERS:
        _COMPILERS[env_key] = _probe_compiler(env_key[0])
    return _COMPILERS[env_key]


def _probe_compiler(cc: str | None) -> tuple[Compiler | None, str]:
    if cc:
        command = tuple(shlex.split(cc))
        exe = shutil.which(command[0]) if command else None
        if exe is None:
            return None, f"CC={cc!r} is not an executable on PATH"
        command = (exe, *command[1:])
    else:
        exe = shutil.which("gcc") or shutil.which("cc")
        if exe is None:
            return None, "CC is not set and neither gcc nor cc is on PATH"
        command = (exe,)
    try:
        proc = subprocess.run(
            [*command, "--version"], capture_output=True, text=True, timeout=30, check=False
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, f"`{' '.join(command)} --version` failed: {exc}"
    if proc.returncode != 0:
        return None, (
            f"`{' '.join(command)} --version` exited with {proc.returncode}: "
            f"{proc.stderr.strip()[:200]}"
        )
    return Compiler(command=command, version=proc.stdout), ""


#: the values of :attr:`BuildInfo.reason` for an NLP that runs uncompiled
UNCOMPILED_REASONS = (
    "jit_off",
    "env_off",
    "no_compiler",
    "too_large",
    "condensed",
    "compile_failed",
)


@dataclasses.dataclass(frozen=True, kw_only=True)
class BuildInfo:
    """How a :class:`~mpc.Solver`'s NLP functions run, and what making them cost.

    Attributes
    ----------
    jit : bool or str
        The option asked (``True``, ``False`` or ``"auto"``).
    compiled : bool
        The solver evaluates compiled C code (else CasADi's virtual machine).
    cache_hit : bool
        The compiled library was already in the cache (built by another process or an
        earlier solver); False when this constructor compiled it, or nothing is compiled.
    compile_time : float
        Seconds this constructor spent getting the compiled library [s]: generating the
        C code, waiting for another process compiling the same NLP, compiling and checking
        the cache. Spent once, in the constructor, so never part of a solve time.
    compiler : str or None
        The compiler's identity (first line of ``--version``), None if none was used.
    library : str or None
        Path of the loaded library.
    note : str
        Why the NLP runs uncompiled, in words (empty when compiled or ``jit=False``).
    dynamics_calls : bool
        The compiled NLP evaluates the dynamics as one function called at each node
        (:func:`mpc.transcription.dynamics_as_calls`) because its inlined code was over
        ``AUTO_MAX_CODE_BYTES``; ``inlined_bytes`` is the size of that code.
    reason : str
        Why the NLP runs uncompiled, one of :data:`UNCOMPILED_REASONS` (empty when
        compiled): ``"jit_off"`` (``jit=False``), ``"env_off"`` (``$OCPTUNE_JIT`` turned
        ``"auto"`` off), ``"no_compiler"``, ``"too_large"`` (generated code over
        ``AUTO_MAX_CODE_BYTES``), ``"condensed"`` (no C code for the rootfinder) or
        ``"compile_failed"`` (the compiler or the cache failed).
    """

    jit: bool | str
    compiled: bool
    cache_hit: bool = False
    compile_time: float = 0.0
    compiler: str | None = None
    library: str | None = None
    note: str = ""
    reason: str = ""
    dynamics_calls: bool = False
    inlined_bytes: int = 0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _casadi_version() -> str:
    """The running CasADi's version (read each time: a test stands in for an upgrade)."""
    return str(getattr(ca, "__version__", "unknown"))


def cache_root(cache_dir: str | None) -> Path:
    """``cache_dir`` or ``$OCPTUNE_CACHE`` or ``~/.cache/ocptune``, with ``/nlp`` appended."""
    base = cache_dir or os.environ.get("OCPTUNE_CACHE") or Path.home() / ".cache" / "ocptune"
    return Path(base) / "nlp"


def cache_key(code: bytes, compiler: Compiler, flags: tuple[str, ...]) -> str:
    """SHA-256 (hex) of the code, CasADi's version, the compiler, the flags, the platform."""
    h = hashlib.sha256()
    for part in (
        code,
        _casadi_version().encode(),
        compiler.version.encode(),
        " ".join(flags).encode(),
        f"{sys.platform} {platform.machine()}".encode(),
    ):
        h.update(hashlib.sha256(part).digest())
    return h.hexdigest()


def _file_digest(path: Path) -> str | None:
    try:
        with open(path, "rb") as fh:
            return hashlib.file_digest(fh, "sha256").hexdigest()
    except OSError:
        return None


def _valid(library: Path, manifest: Path, key: str) -> bool:
    """The manifest names ``key`` and the library's bytes hash to its digest."""
    try:
        meta = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(meta, dict) or meta.get("key") != key:
        return False
    return _file_digest(library) == meta.get("sha256")


@contextlib.contextmanager
def _key_lock(path: Path) -> Iterator[None]:
    """Exclusive ``flock`` on ``path`` (nothing where the platform or file system has none)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: the renames and digests keep the cache correct
        yield
        return
    try:
        fh = open(path, "a+b")  # closed by the with below, on every path
    except OSError as exc:
        raise CompilationError(f"cannot write into the JIT cache {path.parent}: {exc}") from exc
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        except OSError:
            yield
            return
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def generate_code(proto: ca.Function) -> bytes:
    """C code of ``proto``'s dependencies (an ``nlpsol``'s NLP functions)."""
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        try:
            os.chdir(tmp)  # generate_dependencies writes into the working directory
            proto.generate_dependencies("ocptune_nlp.c")
        finally:
            os.chdir(cwd)
        return Path(tmp, "ocptune_nlp.c").read_bytes()


def compiled_library(
    code: bytes,
    compiler: Compiler,
    *,
    cache_dir: str | None,
    label: str,
    flags: tuple[str, ...] | None = None,
) -> tuple[Path, bool]:
    """The cached library of ``code``, compiled first if it is not there.

    Parameters
    ----------
    code : bytes
        The C source.
    compiler : Compiler
    cache_dir : str or None
        See :func:`cache_root`.
    label : str
        What is compiled, for the progress messages (e.g. ``"ms_euler/fatrop"``).
    flags : tuple of str, optional
        Compiler flags; default :data:`JIT_FLAGS` (read at the call).

    Returns
    -------
    path : Path
        The library, its bytes checked against its manifest.
    hit : bool
        Whether it was in the cache already.

    Raises
    ------
    CompilationError
        The cache directory cannot be written or the compiler fails.
    """
    flags = JIT_FLAGS if flags is None else flags
    root = cache_root(cache_dir)
    key = cache_key(code, compiler, flags)
    stem = f"nlp_{key[:32]}"
    library, manifest = root / f"{stem}.so", root / f"{stem}.json"
    if _valid(library, manifest, key):
        return library, True
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CompilationError(f"cannot create the JIT cache directory {root}: {exc}") from exc
    with _key_lock(root / f"{stem}.lock"):
        if _valid(library, manifest, key):  # built by another process while we waited
            return library, True
        if library.exists() or manifest.exists():
            logger.warning("JIT cache: %s does not match its manifest; rebuilding it", library)
        progress_logger.info(
            "compiling the NLP of %s (first use on this machine) ...",
            label,
            extra={"jit_event": "start", "jit_label": label},
        )
        start = time.perf_counter()
        _build(code, compiler, flags, root, library, manifest, key)
        seconds = time.perf_counter() - start
        progress_logger.info(
            "compiled the NLP of %s in %.1f s",
            label,
            seconds,
            extra={"jit_event": "done", "jit_label": label, "jit_seconds": seconds},
        )
    return library, False


def _build(
    code: bytes,
    compiler: Compiler,
    flags: tuple[str, ...],
    root: Path,
    library: Path,
    manifest: Path,
    key: str,
) -> None:
    try:
        work = Path(tempfile.mkdtemp(prefix=".build-", dir=root))
    except OSError as exc:
        raise CompilationError(f"cannot write into the JIT cache {root}: {exc}") from exc
    try:
        src, out = work / "ocptune_nlp.c", work / "ocptune_nlp.so"
        src.write_bytes(code)
        # relative names in the private directory: the library does not record where it
        # was built, so the same inputs give the same bytes
        cmd = [*compiler.command, *flags, "-o", out.name, src.name]
        try:
            proc = subprocess.run(
                cmd,
                cwd=work,
                capture_output=True,
                text=True,
                timeout=_COMPILE_TIMEOUT,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise CompilationError(f"running {cmd[0]} failed: {exc}") from exc
        if proc.returncode != 0:
            raise CompilationError(
                f"compiling the NLP's C code failed (exit code {proc.returncode}):\n"
                f"$ {' '.join(cmd)}\n{proc.stderr.strip()[-2000:]}"
            )
        meta = {
            "key": key,
            "sha256": _file_digest(out),
            "casadi": _casadi_version(),
            "compiler": compiler.identity,
            "flags": list(flags),
        }
        tmp_manifest = work / "manifest.json"
        tmp_manifest.write_text(json.dumps(meta, indent=1))
        os.replace(out, library)
        os.replace(tmp_manifest, manifest)
    finally:
        shutil.rmtree(work, ignore_errors=True)
