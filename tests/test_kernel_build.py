"""The compiled kernels' build, cache, lock and backend state (issue 15 §3).

Every build here goes into a temporary cache (``tmp_path``), never into the shared one. A
build of csrc/kernels.cpp takes a few seconds; the suite does three (two in-process for the
changed-source test, one in a subprocess after a killed build). Subprocesses start from a clean
import, which is what the environment variable and the lock are about.
"""

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import torch

from test_messages import brute_force, random_params
from torchhsmm import kernels
from torchhsmm.messages import forward_backward

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64


def _run(code: str, tmp_path: Path, **env):
    """Run ``code`` in a fresh interpreter with the repo importable and a private extensions cache."""
    full = {**os.environ, "PYTHONPATH": str(ROOT), "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext"), **env}
    for key, value in env.items():
        if value is None:
            full.pop(key)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=full,
                          timeout=240)


needs_compiler = pytest.mark.skipif(kernels.get_backend() != "cpp", reason="the compiled kernels do not build here")


# ------------------------------------------------------------------------------ environment variable


def test_unknown_environment_value_is_refused_at_import(tmp_path):
    run = _run("import torchhsmm", tmp_path, TORCHHSMM_KERNELS="fortran")
    assert run.returncode != 0
    assert "ValueError: the environment variable TORCHHSMM_KERNELS must be one of 'auto', 'torch', 'cpp'; " \
           "got 'fortran'" in run.stderr


def test_cpp_from_the_environment_raises_when_the_build_fails_and_auto_warns_once_at_the_callers_line(tmp_path):
    """No compiler (CXX names a missing program): ``cpp`` is an error naming the reason; ``auto``
    gives one warning, attributed to the user's script line, and the torch path's results."""
    script = tmp_path / "user_script.py"
    script.write_text(textwrap.dedent("""
        import json, sys, warnings
        import torch
        from torchhsmm import kernels
        from torchhsmm.messages import forward_backward
        sys.path.insert(0, sys.argv[1])
        from test_messages import random_params
        params = random_params(3, 4, 6, seed=1)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            first = forward_backward(*params)
            second = forward_backward(*params)
        with kernels.use_backend("torch"):
            ref = forward_backward(*params)
        print(json.dumps({"n": len(caught), "file": caught[0].filename, "line": caught[0].lineno,
                          "message": str(caught[0].message), "backend": kernels.get_backend(),
                          "same": bool(torch.equal(first.state_marginals, ref.state_marginals)
                                       and torch.equal(second.log_likelihood, ref.log_likelihood))}))
    """))
    env = {"PYTHONPATH": str(ROOT), "TORCH_EXTENSIONS_DIR": str(tmp_path / "ext"), "CXX": "no-such-compiler-here"}
    run = subprocess.run([sys.executable, str(script), str(ROOT / "tests")], capture_output=True, text=True,
                         env={**os.environ, **env}, timeout=240)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["n"] == 1 and out["file"] == str(script) and out["line"] == 11, out  # the first forward_backward
    assert out["message"].startswith("torchhsmm: the compiled kernels could not be built (RuntimeError: no C++ "
                                     "compiler: 'no-such-compiler-here' is not on PATH")
    assert out["backend"] == "torch" and out["same"]

    run = _run("""
        from torchhsmm.messages import forward_backward
        from test_messages import random_params
        forward_backward(*random_params(3, 4, 6, seed=1))
    """, tmp_path, TORCHHSMM_KERNELS="cpp", CXX="no-such-compiler-here", PYTHONPATH=f"{ROOT}{os.pathsep}{ROOT / 'tests'}")
    assert run.returncode != 0
    assert "RuntimeError: TORCHHSMM_KERNELS=cpp (or set_backend('cpp')), but the compiled kernels could not be " \
           "built: RuntimeError: no C++ compiler: 'no-such-compiler-here'" in run.stderr


def test_bad_build_timeout_is_refused(monkeypatch):
    for value in ("soon", "0", "-3", "nan"):
        monkeypatch.setenv("TORCHHSMM_BUILD_TIMEOUT", value)
        with pytest.raises(ValueError, match="the environment variable TORCHHSMM_BUILD_TIMEOUT must be a number of "
                                             f"seconds > 0; got '{value}'"):
            kernels._build_timeout()
    monkeypatch.setenv("TORCHHSMM_BUILD_TIMEOUT", "2.5")
    assert kernels._build_timeout() == 2.5
    monkeypatch.delenv("TORCHHSMM_BUILD_TIMEOUT")
    assert kernels._build_timeout() == kernels._DEFAULT_BUILD_TIMEOUT


# ------------------------------------------------------------------------------ set_backend / use_backend


def test_failing_set_backend_keeps_the_previous_choice_and_use_backend_restores(monkeypatch):
    assert kernels._local.backend in kernels.BACKENDS
    with kernels.use_backend("torch"):
        monkeypatch.setattr(kernels, "_library", lambda: None)  # as if the build had failed
        monkeypatch.setitem(kernels._built, "error", "RuntimeError: simulated")
        with pytest.raises(RuntimeError, match="could not be built: RuntimeError: simulated"):
            kernels.set_backend("cpp")
        assert kernels._local.backend == "torch" and kernels.get_backend() == "torch"
        with pytest.raises(RuntimeError, match="could not be built"):
            with kernels.use_backend("cpp"):
                pass
        assert kernels._local.backend == "torch"
        monkeypatch.undo()
        with pytest.raises(KeyError):
            with kernels.use_backend("auto"):
                assert kernels._local.backend == "auto"
                raise KeyError("an error inside the block")
        assert kernels._local.backend == "torch"
        with pytest.raises(ValueError, match=r"backend must be one of .*got 'fortran'"):
            kernels.set_backend("fortran")
        assert kernels._local.backend == "torch"


def _masked_case():
    from test_kernels import _masked_fallback_cases

    return _masked_fallback_cases()[0]


@needs_compiler
def test_two_threads_on_different_backends_get_the_reference_results():
    """Each thread sets its own backend and counts its own fallbacks while the other runs;
    both give the enumeration's answers (the cpp calls release the GIL, so they overlap)."""
    plain = random_params(3, 4, 6, seed=2)
    masked = _masked_case()
    refs = {id(p): brute_force(*p, censored=True) for p in (plain, masked)}
    barrier = threading.Barrier(2)
    seen, errors = {}, []

    def worker(backend, rounds=15):
        try:
            kernels.set_backend(backend)
            before = kernels.counters["masked_backward"]
            barrier.wait()
            for i in range(rounds):
                for params in (plain, masked):
                    post = forward_backward(*params)
                    logz, marg, trans, dur, _, _ = refs[id(params)]
                    torch.testing.assert_close(post.log_likelihood, logz, rtol=1e-12, atol=1e-9)
                    torch.testing.assert_close(post.state_marginals, marg, rtol=0, atol=1e-10)
                    torch.testing.assert_close(post.expected_transitions, trans, rtol=0, atol=1e-10)
                    torch.testing.assert_close(post.expected_durations, dur, rtol=0, atol=1e-10)
                    assert kernels.get_backend() == backend
                    assert kernels.uses_cpp(params[3]) == (backend == "cpp")
            seen[backend] = kernels.counters["masked_backward"] - before
        except BaseException as err:  # reported by the main thread
            errors.append((backend, err))
            barrier.abort()

    outer = kernels._local.backend
    main_count = kernels.counters["masked_backward"]
    threads = [threading.Thread(target=worker, args=(b,)) for b in ("torch", "cpp")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert seen == {"torch": 15, "cpp": 15}  # one masked fallback per masked call, each thread its own
    assert kernels.counters["masked_backward"] == main_count and kernels._local.backend == outer


# ------------------------------------------------------------------------------ floating-point register


def _subnormal_bytes():
    """Subnormal arithmetic in Python floats: a result below tiny (flush-to-zero would make it 0)
    and a subnormal operand (denormals-are-zero would read it as 0). Computed at run time."""
    tiny = sys.float_info.min
    smallest = struct.unpack("<d", struct.pack("<Q", 1))[0]  # 2**-1074
    return struct.pack("<d", tiny / 3.0) + struct.pack("<d", smallest * 4.0)


def _every_entry_point(dtype):
    """One call of each compiled entry point in ``dtype``: forward, backward, Viterbi, the
    online filter step and the prediction."""
    log_init, log_trans, log_dur, log_emit = random_params(3, 5, 8, seed=4, dtype=dtype)
    init, trans, dur = log_init.exp(), log_trans.exp(), log_dur.exp()
    fw = kernels.forward_pass(init, trans, dur, log_emit, None, tables=False)
    beta_end = torch.ones_like(dur) / fw.last.sum()
    kernels.backward_pass(fw, log_emit, init, trans, dur, beta_end, None, False)
    log_surv = log_dur.flip(-1).logcumsumexp(-1).flip(-1)
    kernels.viterbi_pass(log_init + log_surv[:, 0], log_trans, log_dur - log_surv, log_surv[:, 1:] - log_surv[:, :-1],
                         log_emit, None)
    table, _, _ = kernels.filter_step(None, init, trans, dur, log_emit[0])
    kernels.predict_steps(table, trans, dur, log_emit[1], 4)


@needs_compiler
def test_compiled_calls_leave_the_callers_subnormal_arithmetic_alone():
    expected = _subnormal_bytes()
    assert expected[:8] != bytes(8) and expected[8:] != bytes(8)  # this machine computes subnormals
    with kernels.use_backend("cpp"):
        for dtype in (torch.float64, torch.float32):
            _every_entry_point(dtype)
            assert _subnormal_bytes() == expected, f"a {dtype} kernel left flush-to-zero / denormals-are-zero set"
        # and a caller who flushes on purpose keeps flushing
        if torch.set_flush_denormal(True):
            try:
                flushed = _subnormal_bytes()
                assert flushed == bytes(16)
                _every_entry_point(torch.float64)
                assert _subnormal_bytes() == flushed
            finally:
                torch.set_flush_denormal(False)
    assert _subnormal_bytes() == expected


# ------------------------------------------------------------------------------ cache and lock


@needs_compiler
def test_a_changed_source_builds_a_new_library_and_never_loads_the_old_one(tmp_path):
    cache = tmp_path / "cache"
    source = tmp_path / "kernels.cpp"
    original = kernels._SOURCE.read_text()
    source.write_text(original + '\nextern "C" int torchhsmm_probe() { return 1; }\n')
    lib1, info1 = kernels._build_and_load(source, cache, 120.0)
    assert info1["compile_s"] > 0 and lib1.torchhsmm_probe() == 1
    again, info_again = kernels._build_and_load(source, cache, 120.0)  # same source: the cached file
    assert info_again["path"] == info1["path"] and info_again["compile_s"] == 0
    source.write_text(original + '\nextern "C" int torchhsmm_probe() { return 2; }\n')
    lib2, info2 = kernels._build_and_load(source, cache, 120.0)
    assert info2["path"] != info1["path"] and info2["compile_s"] > 0
    assert lib2.torchhsmm_probe() == 2  # the new code, not the library cached under the old source
    libraries = sorted(p.name for p in cache.glob("*.so"))
    assert libraries == sorted([Path(info1["path"]).name, Path(info2["path"]).name])
    assert not [p for p in cache.iterdir() if p.is_dir()], "a temporary build folder was left behind"
    # the name is the library's identity: a file of the same name is what gets loaded, so a
    # stale library can only come back if the source hashes the same
    assert kernels._library_path(source, cache, kernels._compiler()) == Path(info2["path"])


KILLED_BUILDER = """
import fcntl, os, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.makedirs(sys.argv[2])
open(os.path.join(sys.argv[2], "half_written.so"), "wb").write(b"\\x7fELF" + bytes(100))
os.kill(os.getpid(), 9)  # killed half way: the lock file and a partial build stay behind
"""

REPORT = """
import json, time, warnings
start = time.monotonic()
from torchhsmm import kernels
import_s = time.monotonic() - start
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    try:
        backend, error = kernels.get_backend(), None
    except RuntimeError as err:
        backend, error = None, str(err)
print(json.dumps({"backend": backend, "error": error, "info": kernels._built["info"], "import_s": import_s,
                  "total_s": time.monotonic() - start, "warnings": [str(w.message) for w in caught]}))
"""


@needs_compiler
def test_a_killed_build_does_not_block_and_a_hung_one_blocks_only_until_the_timeout(tmp_path):
    """Simulated: a builder takes the lock, writes half a library and is SIGKILLed. A new process
    builds at once (no wait), and its library works. A builder that holds the lock and hangs
    (this test process) makes a new process give up after the timeout: "auto" falls back to
    torch with the warning, "cpp" raises."""
    cache = tmp_path / "ext" / "torchhsmm"
    cache.mkdir(parents=True)
    final = kernels._library_path(kernels._SOURCE, cache, kernels._compiler())
    lock = final.with_name(final.name + ".lock")
    killed = subprocess.run([sys.executable, "-c", KILLED_BUILDER, str(lock), str(cache / f".{final.stem}.dead")],
                            capture_output=True, timeout=60)
    assert killed.returncode == -signal.SIGKILL and lock.exists() and not final.exists()

    timeout = 20.0
    run = _run(REPORT, tmp_path, TORCHHSMM_BUILD_TIMEOUT=str(timeout), TORCHHSMM_KERNELS=None)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["backend"] == "cpp" and out["info"]["path"] == str(final), out
    assert out["info"]["lock_wait_s"] < 1.0, out  # the dead builder's lock file is no lock

    final.unlink()  # so that the next process has to build, and finds the lock held
    timeout = 2.0
    with kernels._file_lock(lock, time.monotonic() + 5, 5):
        auto = _run(REPORT, tmp_path, TORCHHSMM_BUILD_TIMEOUT=str(timeout), TORCHHSMM_KERNELS=None)
        cpp = _run(REPORT, tmp_path, TORCHHSMM_BUILD_TIMEOUT=str(timeout), TORCHHSMM_KERNELS="cpp")
    for run in (auto, cpp):
        assert run.returncode == 0, run.stderr
    auto, cpp = json.loads(auto.stdout), json.loads(cpp.stdout)
    assert auto["backend"] == "torch" and len(auto["warnings"]) == 1, auto
    assert auto["warnings"][0].startswith("torchhsmm: the compiled kernels could not be built (TimeoutError: "
                                          "another process held the build lock")
    assert cpp["backend"] is None and "TimeoutError: another process held the build lock" in cpp["error"], cpp
    for name, out in (("auto", auto), ("cpp", cpp)):
        waited = out["total_s"] - out["import_s"]
        assert timeout <= waited < timeout + 5.0, out  # + the compiler's --version, on a busy machine
    assert not final.exists()


@needs_compiler
def test_a_failing_compilation_leaves_nothing_in_the_cache(tmp_path):
    cache = tmp_path / "cache"
    source = tmp_path / "kernels.cpp"
    source.write_text("this is not C++\n")
    with pytest.raises(RuntimeError, match=r"failed on kernels.cpp:\n.*error"):
        kernels._build_and_load(source, cache, 60.0)
    assert sorted(p.name for p in cache.iterdir()) == [kernels._library_path(source, cache, kernels._compiler()).name
                                                       + ".lock"]  # no library, no temporary folder
