"""Building and lazily loading the project's C++ op namespaces: the Mamba kernel
(``robodreamer.modules.mamba``) and the env kernel (``robodreamer.envs.kernel``, which the
env's fused terms and its native physics step use).

:func:`build_extension` compiles and loads one op library with ``torch.utils.cpp_extension.load``
(cached in ``TORCH_EXTENSIONS_DIR``, one folder per library and source folder, so two checkouts on
one machine never rebuild each other's library), with the vector ISA flags of this CPU
(:func:`cpu_isa_flags`) in its flags and its name. A build holds an OS file lock, which dies with
its process: a build killed half-way (Ctrl-C, a time-out) leaves torch's own lock file behind, and
the next build removes it instead of waiting for it forever. :class:`LazyOps` builds a namespace on first
use and checks it by a self-test; if the build or the test fails, or its switch variable is set
to 0 / false / off / no, the loader holds None and the reason, warns once (not for the switch),
and the caller uses its pure-PyTorch path.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import threading
import warnings
from collections.abc import Callable, Sequence
from typing import Any

_OFF = ("0", "false", "off", "no")


def cpu_isa_flags() -> tuple[str, list[str]]:
    """Pick vector ISA flags this CPU supports (the build name carries the level, so a
    shared cache never hands an AVX-512 binary to a CPU without it)."""
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    if {"avx512f", "avx512vl", "avx512bw", "avx512dq", "fma", "avx2"} <= flags:
        return "avx512", [
            "-mavx512f",
            "-mavx512vl",
            "-mavx512bw",
            "-mavx512dq",
            "-mavx2",
            "-mfma",
            "-mprefer-vector-width=512",
        ]
    if {"avx2", "fma"} <= flags:
        return "avx2", ["-mavx2", "-mfma"]
    return "base", []


def build_extension(
    stem: str,
    version: int,
    sources: Sequence[str],
    *,
    cflags: Sequence[str],
    ldflags: Sequence[str] | None = None,
    include_paths: Sequence[str] | None = None,
    headers: Sequence[str] = (),
) -> None:
    """Compile (once per source change; cached) and load the op library
    ``{stem}_v{version}_{isa}``, its ops registered under ``torch.ops``.

    Args:
        stem, version: the library's name; bump ``version`` when a change the build cache does
            not see (a header) changes an op.
        sources: the ``.cpp`` files. headers: further files that must exist (checked, not compiled).
        cflags: compiler flags; this CPU's ISA flags (:func:`cpu_isa_flags`) are appended.
        ldflags, include_paths: linker flags and include directories (None: none).

    Raises:
        FileNotFoundError: a source or header is missing (package data not installed).
        Exception: whatever the compiler or the loader raises.
    """
    from torch.utils.cpp_extension import load

    for path in (*sources, *headers):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"kernel source {path} is missing (package data not installed?)")
    isa, isa_flags = cpu_isa_flags()
    name = f"{stem}_v{version}_{isa}"
    build_dir = build_directory(name, sources)
    with _exclusive_build(build_dir), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load(
            name,
            sources=list(sources),
            extra_cflags=[*cflags, *isa_flags],
            extra_ldflags=None if ldflags is None else list(ldflags),
            extra_include_paths=None if include_paths is None else list(include_paths),
            build_directory=build_dir,
            is_python_module=False,
            verbose=False,
        )


def build_directory(name: str, sources: Sequence[str]) -> str:
    """The build folder of library ``name`` from ``sources``: torch's folder for the name, then one
    per source folder (the build files name the sources by path, so two checkouts sharing one
    folder would rebuild the library in turn, under each other's loaded copy)."""
    from torch.utils.cpp_extension import _get_build_directory

    source_dir = os.path.dirname(os.path.realpath(sources[0]))
    tag = hashlib.sha1(source_dir.encode()).hexdigest()[:10]
    path = os.path.join(_get_build_directory(name, False), tag)
    os.makedirs(path, exist_ok=True)
    return path


@contextlib.contextmanager
def _exclusive_build(build_dir: str):
    """Hold an OS lock on ``build_dir`` (``flock``: released when the process dies, however it
    dies) and, once held, remove torch's lock file (``lock``): no other build can be running, so
    one that is there was left by a build that was killed, and torch would wait for it forever."""
    with open(os.path.join(build_dir, ".robodreamer_build.flock"), "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)  # closing the file releases it
        baton = os.path.join(build_dir, "lock")
        if os.path.exists(baton):
            warnings.warn(
                f"robodreamer: removed a stale build lock left by a killed build ({baton})",
                RuntimeWarning,
                stacklevel=4,
            )
            os.remove(baton)
        yield


class OpsUnavailable(RuntimeError):
    """Raised by a :class:`LazyOps` build whose prerequisite (another loader's namespace) is
    unavailable and has said why: the loader records the reason without warning a second time."""


class LazyOps:
    """A C++ op namespace built by ``build()`` on the first :meth:`get`, thread-safe.

    Args:
        build: compiles and loads the kernel (and may test it); returns the op namespace.
        switch: environment variable that turns the kernel off (e.g. ``ROBODREAMER_NATIVE_SSM``).
        unavailable: the warning when the build fails, after "robodreamer: " and before the reason.
        check: the self-test, run once after a successful build; it raises if the namespace
            computes something wrong. While it runs, :meth:`get` in its thread returns the
            namespace under test, so the check can exercise the very objects that fetch their
            ops through :meth:`get` (other threads wait for the verdict).

    Attributes:
        ops: the namespace after a successful :meth:`get`, else None.
        error: why it is None (None before the first :meth:`get` and on success).
    """

    def __init__(
        self, build: Callable[[], Any], switch: str, unavailable: str, check: Callable[[], None] | None = None
    ):
        self._build, self.switch, self.unavailable, self._check = build, switch, unavailable, check
        self._lock = threading.Lock()
        self._tried = False
        self._under_test: tuple[int, Any] | None = None  # (the checking thread, the namespace it checks)
        self.ops: Any = None
        self.error: str | None = None

    def get(self):
        """The op namespace, building it on the first call; None if unavailable."""
        if self._tried:
            return self.ops
        under_test = self._under_test
        if under_test is not None and under_test[0] == threading.get_ident():
            return under_test[1]  # the check's own objects ask for the namespace it checks
        with self._lock:
            if self._tried:
                return self.ops
            if os.environ.get(self.switch, "1").lower() in _OFF:
                self.error = f"disabled by {self.switch}"
            else:
                try:
                    ops = self._build()
                    if self._check is not None:
                        self._under_test = (threading.get_ident(), ops)
                        try:
                            self._check()
                        finally:
                            self._under_test = None
                    self.ops = ops
                except OpsUnavailable as e:  # a prerequisite's loader has warned
                    self.ops = None
                    self.error = str(e)
                except Exception as e:  # compiler or ninja missing, self-test, ...
                    self.ops = None
                    text = str(e).strip()
                    self.error = f"{type(e).__name__}: {text.splitlines()[-1] if text else ''}"
                    warnings.warn(f"robodreamer: {self.unavailable} ({self.error})", RuntimeWarning, stacklevel=4)
            self._tried = True
        return self.ops

    def status(self) -> str:
        """'ok' or the reason the kernel is not used (builds it first)."""
        return "ok" if self.get() is not None else str(self.error)
