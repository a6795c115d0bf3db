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
(:func:`use_compilation_cache`), so that only a machine's first fit pays for them. Only
for the programs another capture shares: model selection's choices are compiled in (and
the tile budgets, rounded by ``renderer.rasterize.tile_budget`` so that captures of one
size mostly share them), so the next seed of a 48-frame capture at 128² still took 122 s
against the first's 168 s with the cache empty (140 s before the budgets were rounded).

XLA's backend optimisation level (``--xla_backend_optimization_level``, LLVM's -O) is left
at its default of 2. Level 1 compiles faster and runs slower: the demo test's pipeline
(cache off) 141 -> 88 s, of which compiling 86 -> 52 s; but the default fit of a 48-frame
capture at 128² 183 -> 185 s (run side by side), its displacement steps 9.5 -> 25.1 s;
and the test suite (two workers) 1153 -> 1320 s, with two tests failing on fits that
ended elsewhere (measured 2026-12-21).

Memory is the third: XLA:CPU allocates each run of a compiled program's temporaries as
one block (150 MB for the render benchmark's 512² frame) and frees it at the end, and
glibc's malloc gives such memory back to the kernel: a block over its mmap threshold (at
most 32 MB) is unmapped, and a smaller one is trimmed off the heap once the threshold it
adapts has been passed. So every run faults its temporaries in again, 4 KB at a time.
Measured here on that frame: 22,000-26,000 page faults and 54-62 ms of system time per
126 ms call. :data:`MALLOC_TUNABLES` ask glibc to back the large blocks with 2 MB
transparent huge pages (``hugetlb``) and to keep freed heap memory for the next run (a
fixed mmap threshold, a trim threshold and a top pad). Render benchmark, 224² / 512²
forward+backward+shadow, runs one after the other: 40.0 / 115.9 ms with none, 25.4 / 79.5
with ``hugetlb`` alone, 21.7 / 73.1 with all four. glibc reads its tunables only when a
process starts, so the command line restarts itself once with them set
(:func:`restart_with_malloc_tunables`).
"""

from __future__ import annotations

import functools
import mmap
import os
import platform
import sys
from pathlib import Path

CACHE_VARIABLE = "SUNSTAGE_COMPILE_CACHE"
_CACHE_OFF = {"off", "0", "false", "no"}
# Every program is cached, however fast it compiles: a fit compiles hundreds of small ones
# (the standard capture's default fit 534 programs under 0.2 s, 11 s of compiling in all),
# and reading them back is faster. Its warm fit, alternating runs on 2026-12-25: 136.5,
# 117.4, 139.2, 140.7 s with only programs over 0.2 s cached, 112.1, 111.8, 128.3,
# 129.2 s with all (996 files, 9 MB).
CACHE_MIN_COMPILE_SECONDS = 0.0
# Beyond this size the least recently used entries go (the demo writes about 13 MB, 1,284 files).
CACHE_MAX_BYTES = 2 << 30
FUSION_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters"
HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"
MALLOC_TUNABLES = (
    HUGE_PAGES_TUNABLE,
    "glibc.malloc.mmap_threshold=33554432",  # glibc's largest: blocks up to 32 MB on the heap
    "glibc.malloc.trim_threshold=536870912",  # keep up to 512 MB of freed heap
    "glibc.malloc.top_pad=67108864",  # grow the heap 64 MB at a time
)
# Set in the restarted process, so that it never restarts again.
RESTARTED_VARIABLE = "SUNSTAGE_RESTARTED_WITH_TUNABLES"
TRANSPARENT_HUGE_PAGES = Path("/sys/kernel/mm/transparent_hugepage/enabled")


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


def malloc_tunable_environment(
    environ: dict[str, str],
    *,
    libc: tuple[str, str] | None = None,
    huge_page_mode: str | None = None,
) -> dict[str, str] | None:
    """Return the environment to restart with under :data:`MALLOC_TUNABLES` (after the
    user's other tunables), or None when a restart would change nothing.

    None when: the process is a restart already; ``GLIBC_TUNABLES`` already tunes
    ``glibc.malloc`` (the user's choice wins); or the C library is not glibc 2.35 or later
    (the first with ``hugetlb``). ``hugetlb`` is left out unless the kernel's transparent
    huge pages are in ``madvise`` mode (``always`` gives them without asking, ``never`` not
    at all). ``libc`` and ``huge_page_mode`` default to this machine's
    (``platform.libc_ver()`` and the kernel's setting).
    """
    if environ.get(RESTARTED_VARIABLE):
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc." in tunables:
        return None
    name, version = libc if libc is not None else platform.libc_ver()
    try:
        major, minor = (int(part) for part in version.split(".")[:2])
    except ValueError:
        return None
    if name != "glibc" or (major, minor) < (2, 35):
        return None
    if huge_page_mode is None:
        try:
            huge_page_mode = TRANSPARENT_HUGE_PAGES.read_text()
        except OSError:
            huge_page_mode = ""
    chosen = [
        tunable
        for tunable in MALLOC_TUNABLES
        if tunable != HUGE_PAGES_TUNABLE or "[madvise]" in huge_page_mode
    ]
    joined = ":".join([tunables, *chosen] if tunables else chosen)
    return {**environ, "GLIBC_TUNABLES": joined, RESTARTED_VARIABLE: "1"}


def restart_with_malloc_tunables() -> None:
    """Replace this process with itself, same arguments, under :func:`malloc_tunable_environment`.

    Call it first thing in a process's entry point: nothing done before it survives.
    Returns (and the process goes on as it is) when a restart would change nothing or the
    interpreter cannot be executed again.
    """
    environment = malloc_tunable_environment(dict(os.environ))
    if environment is None or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, sys.orig_argv, environment)
    except OSError:
        return
