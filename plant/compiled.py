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
