"""The JIT vector setting (kneesim._jit_vectors): what it writes, and when it leaves things alone."""
import os
import subprocess
import sys

import pytest

from kneesim import _jit_vectors


def test_user_choice_is_left_alone():
    env = {"NUMBA_CPU_FEATURES": "+avx2"}
    assert _jit_vectors.configure(env) == "user" and env == {"NUMBA_CPU_FEATURES": "+avx2"}
    env = {"NUMBA_CPU_NAME": "haswell"}
    assert _jit_vectors.configure(env) == "user" and "NUMBA_CPU_FEATURES" not in env


def test_opt_out_keeps_numba_default():
    env = {"KNEESIM_VECTOR_BITS": "256"}
    assert _jit_vectors.configure(env) == "256" and "NUMBA_CPU_FEATURES" not in env
    assert _jit_vectors.vector_setting(env).startswith("numba default")


def test_without_avx512_nothing_is_set(monkeypatch):
    monkeypatch.setattr(_jit_vectors, "_cpu_reports_avx512", lambda: False)
    env = {}
    assert _jit_vectors.configure(env) == "256" and env == {}
    assert _jit_vectors.vector_setting(env) == "numba default (the CPU has no AVX-512)"
    monkeypatch.setattr(_jit_vectors, "_cpu_reports_avx512", lambda: True)
    assert _jit_vectors.vector_setting(env).startswith("numba default (LLVM's own vector width")


def test_versions_name_the_cpu_that_timed_them():
    from kneesim.versions import cpu_description, package_versions

    cpu = package_versions()["cpu"]
    assert cpu == cpu_description() and cpu.endswith(" cores")
    name, cores = cpu.rsplit(", ", 1)
    assert name and int(cores.split()[0]) >= 1


def test_on_avx512_the_host_features_plus_no_256_preference(monkeypatch):
    import llvmlite.binding as llvm

    monkeypatch.setattr(_jit_vectors, "_cpu_reports_avx512", lambda: True)
    monkeypatch.setattr(_jit_vectors, "_codegen_built", lambda: False)
    env = {}
    assert _jit_vectors.configure(env) == "512"
    host = llvm.get_host_cpu_features().flatten()
    assert env["NUMBA_CPU_FEATURES"] == f"{host},-prefer-256-bit"  # the host's own set, nothing added
    assert _jit_vectors.vector_setting(env).startswith("512-bit")


def test_too_late_once_numba_built_its_code_generator(monkeypatch):
    monkeypatch.setattr(_jit_vectors, "_cpu_reports_avx512", lambda: True)
    monkeypatch.setattr(_jit_vectors, "_codegen_built", lambda: True)
    env = {}
    assert _jit_vectors.configure(env) == "256" and env == {}


@pytest.mark.skipif(not _jit_vectors._cpu_reports_avx512(), reason="needs an AVX-512 CPU")
def test_kneesim_kernels_compile_to_512_bit_vectors():
    """In a fresh process, kneesim's Kriging group pass uses zmm registers; opted out, it compiles
    as numba's default does on this CPU (ymm on Intel's AVX-512 CPUs, whose LLVM tuning prefers
    256-bit vectors; zmm on AMD Zen 5), judged by a plain numba loop in a process without kneesim."""
    code = ("import numpy as np, numba; import kneesim\n"
            "from kneesim.surrogate import kriging_packed as kp\n"
            "f = numba.njit(fastmath=kp._FASTMATH)(kp._group_sums6.py_func)\n"
            "n = 64; a = [np.ones(n)] * 6\n"
            "f(2, .1, .2, .3, .4, .5, .6, np.ones(6 * n), n, *a, np.zeros(6))\n"
            "print('zmm' in f.inspect_asm(f.signatures[0]))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CPU_FEATURES", "KNEESIM_VECTOR_BITS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
    plain = ("import numpy as np, numba\n"
             "@numba.njit(fastmath=True)\n"
             "def f(a, b):\n"
             "    s = 0.0\n"
             "    for i in range(a.size):\n"
             "        s += a[i] * b[i]\n"
             "    return s\n"
             "f(np.ones(64), np.ones(64))\n"
             "print('zmm' in f.inspect_asm(f.signatures[0]))\n")
    default = subprocess.run([sys.executable, "-c", plain], env=env, capture_output=True, text=True, check=True)
    env["KNEESIM_VECTOR_BITS"] = "256"
    out = subprocess.run([sys.executable, "-c", code + "import os; print('NUMBA_CPU_FEATURES' in os.environ)\n"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [default.stdout.strip(), "False"]
