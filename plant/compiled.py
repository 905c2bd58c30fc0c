"""Compile CasADi functions to C once per machine and load them back.

A function's generated C source is hashed; the shared object lives under
``$CFOT_CACHE`` (default ``~/.cache/cfot``) by that hash, so every process and every
test after the first loads it in milliseconds. Without a C compiler the function runs
in CasADi's virtual machine instead, with a warning: same numbers, slower.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

_loaded: dict[str, ca.Function] = {}


def cache_dir() -> Path:
    return Path(os.environ.get("CFOT_CACHE", Path.home() / ".cache" / "cfot"))


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` as compiled C where a compiler is available, else ``fn`` itself."""
    if os.environ.get("CFOT_NO_COMPILE"):
        return fn
    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        log.warning("no C compiler found: %s runs in CasADi's virtual machine", fn.name())
        return fn
    with tempfile.TemporaryDirectory() as tmp:
        source_name = f"{fn.name()}.c"
        generator = ca.CodeGenerator(source_name, {"with_header": False})
        generator.add(fn)
        generator.generate(tmp + os.sep)
        source = (Path(tmp) / source_name).read_bytes()
        digest = hashlib.sha256(source + ca.__version__.encode()).hexdigest()[:20]
        if digest in _loaded:
            return _loaded[digest]
        target = cache_dir() / f"{fn.name()}_{digest}.so"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_suffix(f".{os.getpid()}.tmp")
            result = subprocess.run(
                [compiler, "-O1", "-shared", "-fPIC", str(Path(tmp) / source_name), "-o", str(partial)],
                capture_output=True,
                text=True,
            )
            if result.returncode != 0:
                log.warning("compiling %s failed, using CasADi's virtual machine: %s", fn.name(), result.stderr[-500:])
                return fn
            os.replace(partial, target)  # atomic: concurrent processes never load half a file
    loaded = ca.external(fn.name(), str(target))
    _loaded[digest] = loaded
    return loaded


class BufferedFunction:
    """``fn`` called through a CasADi ``FunctionBuffer``: flat arrays in, flat arrays out.

    A plain call converts every NumPy argument to a ``DM`` and back, some 30-50 us per
    call whatever the function does (the compiled Riccati recursion of ten steps takes
    7 us); through the buffer the arguments are bound as they lie in memory. Each
    argument is the *column-major* sequence of the input's nonzeros, and each result the
    same of an output's, structural zeros included (an [r, c] output comes back as c rows
    of r: reshape(c, r)).
    """

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{fn.name()}: input {fn.name_in(i)} is sparse; BufferedFunction takes dense inputs")
        self._sizes_in = [fn.nnz_in(i) for i in range(fn.n_in())]
        self._results = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        # Where each output's nonzeros go in its dense column-major form (None: dense already).
        self._scatter = [None if sp.is_dense() else (sp.numel(), np.asarray(sp.find(), dtype=np.intp)) for sp in (fn.sparsity_out(i) for i in range(fn.n_out()))]
        self._buffer, self._eval = fn.buffer()
        for i, res in enumerate(self._results):
            self._buffer.set_res(i, memoryview(res))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        if len(args) != len(self._sizes_in):
            raise ValueError(f"{self.fn.name()} takes {len(self._sizes_in)} arguments, got {len(args)}")
        bound = []  # the buffer holds pointers: keep the arrays alive until the call is done
        for i, (arg, size) in enumerate(zip(args, self._sizes_in, strict=True)):
            flat = np.ascontiguousarray(arg, dtype=float).reshape(-1)
            if flat.size != size:
                raise ValueError(f"{self.fn.name()}: argument {i} has {flat.size} values, {self.fn.name_in(i)} takes {size}")
            self._buffer.set_arg(i, memoryview(flat))
            bound.append(flat)
        self._eval()
        if self._buffer.ret() != 0:
            raise RuntimeError(f"{self.fn.name()} failed (return code {self._buffer.ret()})")
        out = []
        for res, scatter in zip(self._results, self._scatter, strict=True):
            if scatter is None:
                out.append(res.copy())
            else:
                dense = np.zeros(scatter[0])
                dense[scatter[1]] = res
                out.append(dense)
        return out
