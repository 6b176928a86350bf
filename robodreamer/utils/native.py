"""Lazy, once-per-process loading of the project's C++ op namespaces (the Mamba kernel in
``robodreamer.modules.mamba``, the env's fused terms in ``robodreamer.envs.fused``).

Each kernel is compiled on first use by ``torch.utils.cpp_extension.load`` and checked by a
self-test; if the build or the test fails, or its switch variable is set to 0 / false / off /
no, the loader holds None and the reason, warns once (not for the switch), and the caller
uses its pure-PyTorch path.
"""

from __future__ import annotations

import os
import threading
import warnings
from typing import Any, Callable

_OFF = ("0", "false", "off", "no")


class LazyOps:
    """A C++ op namespace built by ``build()`` on the first :meth:`get`, thread-safe.

    Args:
        build: compiles, loads and self-tests the kernel; returns the op namespace.
        switch: environment variable that turns the kernel off (e.g. ``ROBODREAMER_NATIVE_SSM``).
        unavailable: the warning when the build fails, after "robodreamer: " and before the reason.

    Attributes:
        ops: the namespace after a successful :meth:`get`, else None.
        error: why it is None (None before the first :meth:`get` and on success).
    """

    def __init__(self, build: Callable[[], Any], switch: str, unavailable: str):
        self._build, self.switch, self.unavailable = build, switch, unavailable
        self._lock = threading.Lock()
        self._tried = False
        self.ops: Any = None
        self.error: str | None = None

    def get(self):
        """The op namespace, building it on the first call; None if unavailable."""
        if self._tried:
            return self.ops
        with self._lock:
            if self._tried:
                return self.ops
            if os.environ.get(self.switch, "1").lower() in _OFF:
                self.error = f"disabled by {self.switch}"
            else:
                try:
                    self.ops = self._build()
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
