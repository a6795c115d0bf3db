"""The XLA options the command line sets: added once, only if XLA knows them, never over
the user's own."""

import os
import subprocess
import sys

import pytest

from sunstage import xla_flags


def test_the_flag_is_added_to_the_users_other_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    assert xla_flags.prefer_fast_compilation()
    assert xla_flags.prefer_fast_compilation()  # a second call adds nothing
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x --xla_cpu_use_fusion_emitters=false"


def test_the_users_own_choice_wins(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert not xla_flags.prefer_fast_compilation()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


def test_a_flag_this_xla_does_not_define_is_never_set(monkeypatch):
    # XLA aborts the whole process on an unknown flag (checked below), so a jaxlib that
    # dropped the flag must be left as it is.
    assert xla_flags._xla_defines(xla_flags.FUSION_EMITTERS_FLAG)
    assert not xla_flags._xla_defines("--xla_cpu_no_such_flag_in_any_release")
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(xla_flags, "FUSION_EMITTERS_FLAG", "--xla_cpu_no_such_flag_in_any_release")
    assert not xla_flags.prefer_fast_compilation()
    assert "XLA_FLAGS" not in os.environ
    aborted = subprocess.run(
        [sys.executable, "-c", "import jax.numpy as jnp; jnp.ones(2).block_until_ready()"],
        env={**os.environ, "XLA_FLAGS": "--xla_cpu_no_such_flag_in_any_release=1"},
        capture_output=True,
        text=True,
    )
    assert aborted.returncode != 0 and "Unknown flag" in aborted.stderr


def test_the_command_line_sets_it_before_it_runs_a_command(monkeypatch):
    from sunstage.cli import main

    monkeypatch.delenv("XLA_FLAGS", raising=False)
    with pytest.raises(SystemExit):
        main(["model", "--help"])
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=false"


def test_the_compilation_cache_folder_follows_the_variable(monkeypatch, tmp_path):
    monkeypatch.delenv(xla_flags.CACHE_VARIABLE, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert xla_flags.compilation_cache_folder() == tmp_path / "xdg" / "sunstage" / "jax"
    monkeypatch.setenv(xla_flags.CACHE_VARIABLE, str(tmp_path / "mine"))
    assert xla_flags.compilation_cache_folder() == tmp_path / "mine"
    for off in ("off", "OFF", "0", "no"):
        monkeypatch.setenv(xla_flags.CACHE_VARIABLE, off)
        assert xla_flags.compilation_cache_folder() is None


_COMPILE_ONCE = """
import jax, jax.numpy as jnp, jax.monitoring
from sunstage import xla_flags
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None)
print(xla_flags.use_compilation_cache())
jax.jit(lambda x: jnp.sin(x) * 3.0 + x @ x.T)(jnp.ones((7, 7))).block_until_ready()
print(len(hits))
"""


def test_a_second_process_reads_what_the_first_compiled(tmp_path):
    folder = tmp_path / "cache"
    env = {**os.environ, xla_flags.CACHE_VARIABLE: str(folder)}

    def run():
        done = subprocess.run([sys.executable, "-c", _COMPILE_ONCE], env=env, check=True,
                              capture_output=True, text=True)  # fmt: skip
        return done.stdout.split()

    assert run() == [str(folder), "0"]  # compiled, and written, tiny as the program is
    assert any(folder.glob("*-cache"))
    used, hits = run()  # read back (the program and the eager ones before it)
    assert used == str(folder) and int(hits) >= 1
    env[xla_flags.CACHE_VARIABLE] = "off"
    assert run() == ["None", "0"]


def _cache_in_use(env: dict, before: str = "") -> str:
    code = f"import jax\n{before}\nfrom sunstage import xla_flags\n"
    code += "print(xla_flags.use_compilation_cache(), jax.config.jax_compilation_cache_dir)"
    done = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True,
                          text=True)  # fmt: skip
    return done.stdout.strip()


def test_a_cache_already_set_up_is_kept_and_an_unwritable_one_is_skipped(tmp_path):
    env = {**os.environ, xla_flags.CACHE_VARIABLE: str(tmp_path / "elsewhere")}
    chosen = f"jax.config.update('jax_compilation_cache_dir', '{tmp_path / 'chosen'}')"
    assert _cache_in_use(env, chosen) == f"{tmp_path / 'chosen'} {tmp_path / 'chosen'}"
    assert not (tmp_path / "elsewhere").exists()
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    env[xla_flags.CACHE_VARIABLE] = str(blocker / "cache")
    assert _cache_in_use(env) == "None None"


def test_every_command_but_the_benchmarks_uses_the_compilation_cache():
    from sunstage.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["evaluate", "fit", "capture"]).compilation_cache
    assert parser.parse_args(["fit", "capture", "--out", "out"]).compilation_cache
    assert not parser.parse_args(["bench", "--quick"]).compilation_cache  # times compiling


GLIBC = ("glibc", "2.36")
MADVISE = "always [madvise] never\n"


def test_the_malloc_restart_adds_the_tunables_once_and_only_where_it_changes_something():
    base = {"PATH": "/bin"}
    restart = xla_flags.malloc_tunable_environment(base, libc=GLIBC, huge_page_mode=MADVISE)
    assert restart["GLIBC_TUNABLES"].split(":") == list(xla_flags.MALLOC_TUNABLES)
    assert xla_flags.HUGE_PAGES_TUNABLE in xla_flags.MALLOC_TUNABLES
    assert restart["PATH"] == "/bin" and restart[xla_flags.RESTARTED_VARIABLE] == "1"
    assert xla_flags.malloc_tunable_environment(restart, libc=GLIBC, huge_page_mode=MADVISE) is None
    others = {**base, "GLIBC_TUNABLES": "glibc.rtld.optional_static_tls=512"}
    joined = xla_flags.malloc_tunable_environment(others, libc=GLIBC, huge_page_mode=MADVISE)
    assert joined["GLIBC_TUNABLES"].split(":") == [
        "glibc.rtld.optional_static_tls=512",
        *xla_flags.MALLOC_TUNABLES,
    ]
    for users in ("glibc.malloc.hugetlb=0", "glibc.malloc.arena_max=2"):
        tuned = {**base, "GLIBC_TUNABLES": users}
        assert (
            xla_flags.malloc_tunable_environment(tuned, libc=GLIBC, huge_page_mode=MADVISE) is None
        )
    for libc in (("glibc", "2.34"), ("", ""), ("musl", "1.2")):
        assert xla_flags.malloc_tunable_environment(base, libc=libc, huge_page_mode=MADVISE) is None
    # Huge pages are asked for only where the kernel gives them on request.
    for mode in ("[always] madvise never", "always madvise [never]", ""):
        kept = xla_flags.malloc_tunable_environment(base, libc=GLIBC, huge_page_mode=mode)
        expected = [t for t in xla_flags.MALLOC_TUNABLES if t != xla_flags.HUGE_PAGES_TUNABLE]
        assert kept["GLIBC_TUNABLES"].split(":") == expected


_HUGE_PAGES_IN_USE = """
import os, re, sys
from sunstage import xla_flags
xla_flags.restart_with_malloc_tunables()
import numpy as np
block = np.ones(64 << 20, np.uint8)  # over malloc's mmap threshold: mapped for itself
address = block.ctypes.data
huge = 0
for mapping in open("/proc/self/smaps").read().split("\\n"):
    fields = re.match(r"([0-9a-f]+)-([0-9a-f]+) ", mapping)
    if fields:
        inside = int(fields[1], 16) <= address < int(fields[2], 16)
    elif inside and mapping.startswith("AnonHugePages:"):
        huge = int(mapping.split()[1])
print(os.environ.get("GLIBC_TUNABLES"), huge, sys.argv[1:])
"""


@pytest.mark.skipif(
    xla_flags.HUGE_PAGES_TUNABLE
    not in (xla_flags.malloc_tunable_environment({}) or {}).get("GLIBC_TUNABLES", ""),
    reason="glibc older than 2.35, or transparent huge pages not in madvise mode",
)
def test_a_restarted_process_keeps_its_arguments_and_gets_huge_pages():
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES",)}
    env.pop(xla_flags.RESTARTED_VARIABLE, None)
    done = subprocess.run([sys.executable, "-c", _HUGE_PAGES_IN_USE, "a", "b c"], env=env,
                          check=True, capture_output=True, text=True)  # fmt: skip
    tunables, huge_kb, argv = done.stdout.strip().split(" ", 2)
    assert tunables.split(":") == list(xla_flags.MALLOC_TUNABLES)
    assert argv == "['a', 'b c']"
    assert int(huge_kb) >= 32 << 10  # most of the 64 MB block came in 2 MB pages


def test_the_command_line_restarts_itself_under_the_tunables_when_it_is_the_process():
    code = (
        "import os, sys\n"
        "print(os.environ.get('GLIBC_TUNABLES'), flush=True)\n"
        "from sunstage.cli import main\n"
        "sys.argv = ['sunstage', 'model', '--help']\n"
        "main()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    env.pop(xla_flags.RESTARTED_VARIABLE, None)
    expected = xla_flags.malloc_tunable_environment(env)
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    if expected is None:  # nothing to gain on this machine: no restart
        assert lines[0] == "None" and lines[1].startswith("usage: sunstage model")
    else:  # printed once before the restart and once after, then the command ran
        assert lines[:2] == ["None", expected["GLIBC_TUNABLES"]]
        assert lines[2].startswith("usage: sunstage model")
