import os
import subprocess
import sys

from exumi_jax.xla_flags import CPU_DEFAULTS, ONE_CORE, add_flags, apply_cpu_defaults


def test_defaults_are_added_once_and_user_flags_win():
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    added = apply_cpu_defaults(env)
    assert len(added) == len(CPU_DEFAULTS)
    assert env["XLA_FLAGS"].startswith("--xla_force_host_platform_device_count=4 ")
    assert apply_cpu_defaults(env) == []  # idempotent
    user = {"XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=true"}
    apply_cpu_defaults(user)
    assert "scheduler=true" in user["XLA_FLAGS"] and "scheduler=false" not in user["XLA_FLAGS"]


def test_opt_out_leaves_the_environment_alone():
    env = {"EXUMI_XLA_DEFAULTS": "0"}
    assert apply_cpu_defaults(env) == [] and "XLA_FLAGS" not in env


def test_add_flags_keeps_what_is_set():
    env = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=true"}
    assert add_flags(ONE_CORE, env) == [] and env["XLA_FLAGS"].endswith("=true")
    assert add_flags(ONE_CORE, {}) == ["--xla_cpu_multi_thread_eigen=false"]


def test_importing_the_package_applies_them_and_jax_accepts_them():
    # the one-core flags too (unknown XLA flags abort the process)
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "EXUMI_XLA_DEFAULTS")}
    code = (
        "import os, exumi_jax, jax; from exumi_jax.xla_flags import ONE_CORE, add_flags; "
        "add_flags(ONE_CORE); jax.numpy.ones(2).sum(); print(os.environ['XLA_FLAGS'])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    for name in {**CPU_DEFAULTS, **ONE_CORE}:
        assert f"--{name}=" in out.stdout
