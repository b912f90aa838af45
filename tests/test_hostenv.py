"""Host settings: when the CLI re-executes itself with malloc on huge pages, and `sonnet-jax env`."""

import os
import subprocess
import sys

import pytest

from sonnet_jax import hostenv


def test_hugepage_env_rules():
    base = {"PATH": "/bin"}
    env = hostenv.hugepage_env(base, thp="madvise", glibc_ok=True)
    assert env["GLIBC_TUNABLES"] == hostenv.HUGETLB and env["SONNET_JAX_HUGEPAGES"] == "0"
    env = hostenv.hugepage_env({**base, "GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, thp="always", glibc_ok=True)
    assert env["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:" + hostenv.HUGETLB  # kept, then ours
    assert hostenv.hugepage_env(base, thp="never", glibc_ok=True) is None
    assert hostenv.hugepage_env(base, thp="", glibc_ok=True) is None  # mode unknown
    assert hostenv.hugepage_env(base, thp="madvise", glibc_ok=False) is None
    assert hostenv.hugepage_env({**base, "SONNET_JAX_HUGEPAGES": "0"}, thp="madvise", glibc_ok=True) is None
    assert (
        hostenv.hugepage_env({**base, "GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, thp="madvise", glibc_ok=True) is None
    )  # the user's own choice wins


def test_thp_mode_parses_the_sysfs_line(tmp_path):
    p = tmp_path / "enabled"
    p.write_text("always [madvise] never\n")
    assert hostenv.thp_mode(str(p)) == "madvise"
    p.write_text("garbage\n")
    assert hostenv.thp_mode(str(p)) is None
    assert hostenv.thp_mode(str(tmp_path / "missing")) is None


@pytest.mark.slow
def test_console_entry_reexecs_once_and_env_reports(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "SONNET_JAX_HUGEPAGES")}
    code = "import sys; from sonnet_jax.cli import entry; sys.argv = ['sonnet-jax', 'env']; sys.exit(entry())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "conv_impl 'auto' resolves to:" in out.stdout and "oneDNN convolution:" in out.stdout
    expect = hostenv.hugepage_env(env)
    line = next(x for x in out.stdout.splitlines() if x.startswith("transparent huge pages"))
    if expect is None:
        assert "GLIBC_TUNABLES=''" in line
    else:
        assert hostenv.HUGETLB in line
