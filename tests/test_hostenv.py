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


CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model\t\t: 49
model name\t: AMD EPYC 7B12
flags\t\t: fpu sse2 avx fma avx2 bmi2

processor\t: 1
model name\t: another CPU
flags\t\t: fpu avx512f amx_tile
"""


def test_cpu_is_named_by_model_family_and_vector_isas(tmp_path):
    p = tmp_path / "cpuinfo"
    p.write_text(CPUINFO)
    assert hostenv.cpuinfo_fields(str(p))["model name"] == "AMD EPYC 7B12"  # the first processor's block
    assert hostenv.cpu_flags(str(p)) == {"fpu", "sse2", "avx", "fma", "avx2", "bmi2"}
    line = hostenv.cpu_line(str(p))
    assert line.startswith("cpu AMD EPYC 7B12 (family 23 model 49; avx2, fma)") and "avx512" not in line
    p.write_text(CPUINFO.split("\n\n")[1].replace("processor", "\nprocessor"))
    assert "(family ? model ?; avx512f, amx_tile)" in hostenv.cpu_line(str(p))
    p.write_text("model name\t: plain\n")
    assert "none of avx2, fma" in hostenv.cpu_line(str(p))
    missing = str(tmp_path / "missing")
    assert hostenv.cpuinfo_fields(missing) is None and hostenv.cpu_flags(missing) is None
    assert f"(no {missing})" in hostenv.cpu_line(missing)


@pytest.mark.slow
def test_console_entry_reexecs_once_and_env_reports(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "SONNET_JAX_HUGEPAGES")}
    code = "import sys; from sonnet_jax.cli import entry; sys.argv = ['sonnet-jax', 'env']; sys.exit(entry())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "conv_impl 'auto' resolves to:" in out.stdout and "oneDNN convolution:" in out.stdout
    assert hostenv.cpu_line() in out.stdout.splitlines()  # the CPU is named
    expect = hostenv.hugepage_env(env)
    line = next(x for x in out.stdout.splitlines() if x.startswith("transparent huge pages"))
    if expect is None:
        assert "GLIBC_TUNABLES=''" in line
    else:
        assert hostenv.HUGETLB in line
