import os
import subprocess
import sys
import textwrap

import pytest

from exumi_jax import host_malloc
from exumi_jax.host_malloc import TUNABLES, malloc_tunables_env


@pytest.fixture
def glibc(monkeypatch):
    monkeypatch.setattr(host_malloc, "_glibc_supports_hugetlb", lambda: True)


def test_tunables_are_added_to_the_users_and_theirs_win(glibc):
    env = malloc_tunables_env({"GLIBC_TUNABLES": "glibc.malloc.top_pad=1", "PATH": "/bin"})
    items = env["GLIBC_TUNABLES"].split(":")
    assert items[0] == "glibc.malloc.top_pad=1"  # the user's value stays, and only once
    assert sum(x.startswith("glibc.malloc.top_pad=") for x in items) == 1
    assert f"glibc.malloc.hugetlb={TUNABLES['glibc.malloc.hugetlb']}" in items
    assert env["PATH"] == "/bin"
    # a process that already runs with them (the re-executed one) changes nothing
    assert malloc_tunables_env(env) is None
    full = ":".join(f"{k}={v}" for k, v in TUNABLES.items())
    assert malloc_tunables_env({"GLIBC_TUNABLES": full}) is None


def test_opt_out_and_other_c_libraries_change_nothing(glibc, monkeypatch):
    assert malloc_tunables_env({"EXUMI_MALLOC_TUNING": "0"}) is None
    monkeypatch.setattr(host_malloc, "_glibc_supports_hugetlb", lambda: False)
    assert malloc_tunables_env({}) is None


def test_reexec_runs_the_same_command_once_with_the_tunables(tmp_path):
    if malloc_tunables_env({}) is None:
        pytest.skip("not Linux with glibc >= 2.35: the re-exec is a no-op here by design")
    script = tmp_path / "entry.py"
    script.write_text(
        textwrap.dedent("""
        import os, sys
        print("start", sys.argv[1:], flush=True)
        from exumi_jax.host_malloc import reexec_with_malloc_tunables
        reexec_with_malloc_tunables()
        print("tunables", os.environ.get("GLIBC_TUNABLES"))
        """)
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("GLIBC_", "EXUMI_MALLOC"))}
    out = subprocess.run(
        [sys.executable, str(script), "a=1"], env=env, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    assert out[:2] == ["start ['a=1']", "start ['a=1']"], out  # re-executed once, same argv
    assert len(out) == 3 and "glibc.malloc.hugetlb=1" in out[2]
