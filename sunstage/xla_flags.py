"""XLA options for the processes sunstage starts: its command line, benchmarks and tests.

XLA:CPU compiles fused loops with one of two code generators. The newer MLIR "fusion
emitters", its default, compile each program about 1.4-1.8x slower than the LLVM IR
emitters before them, and a fit is mostly compilation at the sizes it runs on a CPU.
Measured here, one run after the other: the demo test's pipeline (``sunstage demo`` on 6
frames at 64²) 231 -> 152 s, of which compiling 164 -> 93 s; a one-op eager call 47 -> 30
ms; the test suite 1104 -> 912 s; the default fit of the standard capture (``sunstage
fit``, coarse and photometric) 479 -> 388 s. The compiled code runs about as fast: the
render benchmark's 224² forward+backward+shadow frame took 46 and 52 ms with the fusion
emitters and 52 and 58 ms without, in alternating runs, within this machine's noise.
Both compute the same operations in float32, but not always with the same rounding, so
a long fit can end in a slightly different place (the default fit's sun direction moved
by 0.05 degrees). So the command line asks for the older emitters, unless the user's
``XLA_FLAGS`` already says which to use.

XLA reads ``XLA_FLAGS`` once, when JAX first starts its CPU backend, and it aborts the
process on a flag it does not know. The flag is therefore only added if the library
that parses it defines it (a later jaxlib may drop it), and it only takes effect if
nothing in the process has run a JAX computation yet.

Compilation is also what a second fit on the same machine would repeat: the same steps at
the same shapes. The command line therefore keeps compiled programs in a persistent cache
(:func:`use_compilation_cache`), so that only a machine's first fit pays for them.
"""

from __future__ import annotations

import functools
import mmap
import os
from pathlib import Path

CACHE_VARIABLE = "SUNSTAGE_COMPILE_CACHE"
_CACHE_OFF = {"off", "0", "false", "no"}
# Programs compiled faster than this are not worth a file each (a fit compiles hundreds of
# one-operation programs in milliseconds; its steps take seconds).
CACHE_MIN_COMPILE_SECONDS = 0.2
# Beyond this size the least recently used entries go (the demo writes about 10 MB).
CACHE_MAX_BYTES = 2 << 30
FUSION_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters"


@functools.cache  # a miss reads all of jaxlib (0.2 s); the command line asks per command
def _xla_defines(flag: str) -> bool:
    """Whether jaxlib's shared libraries name ``flag`` (each flag is a string in them)."""
    try:
        import jaxlib
    except ImportError:
        return False
    needle = flag.removeprefix("--").encode()
    for library in sorted(Path(jaxlib.__file__).parent.glob("*.so")):
        try:
            with (
                library.open("rb") as file,
                mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data,
            ):
                if data.find(needle) >= 0:
                    return True
        except (OSError, ValueError):  # unreadable, or empty (mmap of 0 bytes)
            continue
    return False


def prefer_fast_compilation() -> bool:
    """Add ``--xla_cpu_use_fusion_emitters=false`` to ``XLA_FLAGS``; return whether it is set.

    Leaves ``XLA_FLAGS`` alone if it already mentions the flag (the user's choice wins) or
    if this jaxlib does not define it.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if FUSION_EMITTERS_FLAG in flags:
        return f"{FUSION_EMITTERS_FLAG}=false" in flags
    if not _xla_defines(FUSION_EMITTERS_FLAG):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {FUSION_EMITTERS_FLAG}=false".strip()
    return True


def compilation_cache_folder() -> Path | None:
    """Return where the command line caches compiled programs, or None where it does not.

    ``$SUNSTAGE_COMPILE_CACHE`` names the folder, or turns the cache off with ``off``;
    unset, it is ``$XDG_CACHE_HOME/sunstage/jax`` (``~/.cache/sunstage/jax``)."""
    setting = os.environ.get(CACHE_VARIABLE, "").strip()
    if setting.lower() in _CACHE_OFF:
        return None
    if setting:
        return Path(setting).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sunstage" / "jax"


def use_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache in :func:`compilation_cache_folder`;
    return the folder in use (None: off, or the folder cannot be made).

    A cache entry is found by the program's text and the compiler's version and options
    (``XLA_FLAGS`` included), so a hit returns what compiling would. A cache the process
    already set up (the test suite's) is left as it is."""
    import jax

    chosen = jax.config.jax_compilation_cache_dir
    if chosen:
        return Path(chosen)
    folder = compilation_cache_folder()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: compile every time, as without the cache
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_SECONDS)
    # A size limit also turns on the cache's file locks: two fits may share the folder.
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return folder
