"""The per-step recursions of the HSMM, each written once, with a compiled fast path.

Every message-passing routine of the library (``messages``, ``online.Filter``, ``policy`` and
the HMM baseline) is built from the functions here:

* :func:`emit_step` — condition a predicted residual-time table on one emission (paper eq. 14);
* :func:`propagate` — one step of the residual-time shift register (eq. 10-11);
* :func:`backward_step` — one step of the matching scaled backward pass;
* :func:`viterbi_step` — one max-product step over the elapsed-time table;
* :func:`predict_steps` — the renewal prediction over a horizon (eq. 12-13), and
  :class:`BlockedPredictor`, the same solved a block of steps at a time (the pure-torch fast path
  of the online filter, with :func:`predict_steps` as its plain reference);
* :func:`riccati_sweep` — the LQT's backward Riccati sweep (eq. 15-17), compiled only: its torch
  reference is the recursion of :class:`torchhsmm.lqt.LQTSolver`, which calls it.

The loops over time (:func:`forward_pass`, :func:`backward_pass`, :func:`viterbi_pass`,
:func:`filter_step`, :func:`predict_steps`) have two backends. ``"torch"`` is the plain
reference: the per-step functions above in a Python loop, differentiable, any dtype and
device. ``"cpp"`` runs the same loops fused in compiled C++ (``csrc/kernels.cpp``), for float32
and float64 CPU tensors without autograd. The library is compiled at first use into
``$TORCH_EXTENSIONS_DIR/torchhsmm`` (torch's extensions cache by default) under a name that
hashes the source, the compiler, the flags and torch's version, so a changed source never loads
an old library; the build writes a temporary file renamed into place, under a file lock that a
killed build cannot leave held, and gives up after ``TORCHHSMM_BUILD_TIMEOUT`` seconds (300 by
default). Where it cannot be built, one warning (at the caller's line) is issued and the torch
backend is used. Choose with :func:`set_backend` / :func:`use_backend` (per thread) or the
environment variable ``TORCHHSMM_KERNELS`` (``auto``, ``torch`` or ``cpp``; ``cpp`` raises
instead of falling back); tests run every brute-force check under both.

Numerics. All dtype-dependent bounds come from :func:`exp_bound`.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import MutableMapping
from pathlib import Path
from typing import Dict, NamedTuple, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ._checks import warn_at_caller

__all__ = [
    "BACKENDS",
    "exp_bound",
    "work_dtype",
    "set_backend",
    "get_backend",
    "use_backend",
    "uses_cpp",
    "emit_step",
    "propagate",
    "backward_step",
    "viterbi_step",
    "DurationBand",
    "duration_band",
    "ForwardPass",
    "forward_pass",
    "backward_pass",
    "viterbi_pass",
    "filter_step",
    "prediction_tables",
    "predict_steps",
    "BlockedPredictor",
    "PREDICT_BLOCK",
    "riccati_sweep",
    "counters",
]

BACKENDS = ("auto", "torch", "cpp")
_ENV = "TORCHHSMM_KERNELS"


def exp_bound(dtype: torch.dtype) -> float:
    """Largest exponent the scaled recursions exponentiate: ``-log(finfo(dtype).tiny)``.

    ≈ 708.4 in float64, 87.3 in float32. ``exp(bound) = 1 / tiny`` is finite, and a weight
    ``exp(bound)`` times a probability ``≤ 1`` cannot overflow, so an unreachable state (zero
    mass) emitting far above the reachable ones stays an exact zero instead of ``0 · inf = NaN``;
    a reachable state needs ``e - shift ≤ -log(mass) ≤ bound`` and is never clipped.
    """
    return -math.log(torch.finfo(dtype).tiny)


def work_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """The dtype the message passing computes in: float64 for any lower-precision input.

    The scaled recursions keep a hypothesis only while its weight relative to the best one stays
    above ``finfo.tiny`` (e⁻⁸⁷ in float32, e⁻⁷⁰⁸ in float64); with emissions 90 nats apart, a
    float32 table would drop hypotheses that a later emission makes the best one (a wrong
    likelihood and marginals, NaN where nothing is left). Results are returned in the inputs'
    dtype.
    """
    out = dtypes[0]
    for d in dtypes[1:]:
        out = torch.promote_types(out, d)
    return out if out == torch.float64 else torch.float64


# ------------------------------------------------------------------------------------ backend

_BUILD_TIMEOUT_ENV = "TORCHHSMM_BUILD_TIMEOUT"
_DEFAULT_BUILD_TIMEOUT = 300.0  # seconds: waiting for another process's build plus compiling
# -fopenmp-simd: the reduction loops vectorise (omp simd pragmas), no OpenMP runtime
_CFLAGS = ("-O3", "-fopenmp-simd", "-std=c++17", "-fPIC", "-shared")
_SOURCE = Path(__file__).resolve().with_name("csrc") / "kernels.cpp"


def _backend_from_env() -> str:
    value = os.environ.get(_ENV, "auto")
    if value not in BACKENDS:
        raise ValueError(f"the environment variable {_ENV} must be one of 'auto', 'torch', 'cpp'; got {value!r}")
    return value


_DEFAULT_BACKEND = _backend_from_env()  # read at import: a typo fails at once instead of running as "auto"


class _ThreadState(threading.local):
    """The backend choice and the counters, per thread (a new thread starts from ``TORCHHSMM_KERNELS``)."""

    def __init__(self):
        self.backend = _DEFAULT_BACKEND
        self.counters = {"masked_backward": 0}


_local = _ThreadState()


class _Counters(MutableMapping):
    """How often each exact fallback ran in the calling thread (tests assert that they are reached)."""

    def __getitem__(self, key):
        return _local.counters[key]

    def __setitem__(self, key, value):
        _local.counters[key] = value

    def __delitem__(self, key):
        del _local.counters[key]

    def __iter__(self):
        return iter(_local.counters)

    def __len__(self):
        return len(_local.counters)

    def __repr__(self):
        return repr(_local.counters)


counters = _Counters()

# the compiled library is one per process: loaded once, or failed once (with the reason kept)
_built = {"done": False, "lib": None, "error": None, "warned": False, "info": None}
_lock = threading.Lock()


def set_backend(name: str) -> None:
    """Select the kernels of the calling thread: "auto" (compiled when it builds, else torch),
    "torch" or "cpp".

    "cpp" builds the library now and raises RuntimeError if that fails; the previous choice is
    then kept. The choice is per thread; a new thread starts from ``TORCHHSMM_KERNELS``.
    """
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {name!r}")
    if name == "cpp":
        _compiled(required=True)
    _local.backend = name


@contextlib.contextmanager
def use_backend(name: str):
    """Context manager: :func:`set_backend` inside, the thread's previous choice restored on exit
    (also when the block raises, and unchanged when ``set_backend`` itself fails)."""
    previous = _local.backend
    set_backend(name)
    try:
        yield
    finally:
        _local.backend = previous


def get_backend() -> str:
    """The backend the calling thread uses: "cpp" or "torch" (what "auto" resolved to).

    Raises RuntimeError when the choice is "cpp" and the library cannot be built.
    """
    choice = _local.backend
    if choice == "torch":
        return "torch"
    return "cpp" if _compiled(required=choice == "cpp") is not None else "torch"


def _compiled(required: bool):
    """The loaded library, or None (one warning per process, at the user's call site); with
    ``required`` a RuntimeError instead of None."""
    lib = _library()
    if lib is None:
        if required:
            raise RuntimeError(f"{_ENV}=cpp (or set_backend('cpp')), but the compiled kernels could not be built: "
                               f"{_built['error']}; use 'torch' or 'auto'")
        with _lock:
            warn, _built["warned"] = not _built["warned"], True
        if warn:
            warn_at_caller(f"torchhsmm: the compiled kernels could not be built ({_built['error']}); "
                            "using the pure-torch kernels (same results, slower)")
    return lib


def _library():
    if _built["done"]:
        return _built["lib"]
    with _lock:
        if not _built["done"]:
            try:
                _built["lib"], _built["info"] = _build_and_load(_SOURCE, _cache_dir(), _build_timeout())
            except Exception as err:  # no compiler, a failed or timed-out build, a read-only cache, ...
                text = str(err).strip()
                last = text.splitlines()[-1] if text else repr(err)
                _built["error"] = f"{type(err).__name__}: {last}"
            _built["done"] = True
    return _built["lib"]


def _cache_dir() -> Path:
    """``$TORCH_EXTENSIONS_DIR/torchhsmm`` (default: torch's extensions cache)."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if not root:
        from torch.utils.cpp_extension import get_default_build_root

        root = get_default_build_root()
    return Path(root) / "torchhsmm"


def _build_timeout() -> float:
    value = os.environ.get(_BUILD_TIMEOUT_ENV)
    if value is None:
        return _DEFAULT_BUILD_TIMEOUT
    try:
        seconds = float(value)
    except ValueError:
        seconds = math.nan
    if not seconds > 0:
        raise ValueError(f"the environment variable {_BUILD_TIMEOUT_ENV} must be a number of seconds > 0; "
                         f"got {value!r}")
    return seconds


def _compiler() -> str:
    name = os.environ.get("CXX", "c++")
    path = shutil.which(name)
    if path is None:
        raise RuntimeError(f"no C++ compiler: {name!r} is not on PATH (set CXX)")
    return path


def _library_path(source: Path, cache_dir: Path, compiler: str) -> Path:
    """Where the library of this source is cached: the name holds a hash of the source, the
    compiler (path and version), the flags, torch's version and the machine, so that a changed
    source or set-up builds a new file and an old one is never loaded."""
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    h = hashlib.sha256()
    for part in (source.read_bytes(), compiler.encode(), version.encode(), " ".join(_CFLAGS).encode(),
                 torch.__version__.encode(), platform.machine().encode(), platform.system().encode()):
        h.update(len(part).to_bytes(8, "little") + part)
    return cache_dir / f"torchhsmm_kernels_{h.hexdigest()[:20]}.so"


@contextlib.contextmanager
def _file_lock(path: Path, deadline: float, timeout: float):
    """An exclusive ``flock`` on ``path``, waited for until ``deadline`` (time.monotonic()).

    The kernel releases a flock when its holder dies, so a build killed half way (out of memory,
    Ctrl-C, SIGKILL) leaves a file but no lock; only a live, hung builder can make us wait, and
    then for at most the timeout (TimeoutError).
    """
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise TimeoutError(f"another process held the build lock {path} for more than {timeout:g} s "
                                       f"(a hung build? end it, or raise {_BUILD_TIMEOUT_ENV})") from None
                time.sleep(0.05)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _build_and_load(source: Path, cache_dir: Path, timeout: float):
    """Compile ``source`` into the cache (unless there) and load it; returns (library, info).

    The compiler writes into a private temporary folder and the result is renamed into place
    (atomic on one file system), so the cache never holds a half-written library; builders of
    the same file take turns under :func:`_file_lock`. Lock wait and compilation together stop
    after ``timeout`` seconds. info: path, seconds waited for the lock, seconds compiling
    (0 when the cached file was used).
    """
    start = time.monotonic()
    deadline = start + timeout
    compiler = _compiler()
    final = _library_path(source, cache_dir, compiler)
    waited = compiled = 0.0
    if not final.exists():
        cache_dir.mkdir(parents=True, exist_ok=True)
        with _file_lock(final.with_name(final.name + ".lock"), deadline, timeout):
            waited = time.monotonic() - start
            if not final.exists():  # another process may have built it while we waited
                tmp = Path(tempfile.mkdtemp(prefix=f".{final.stem}.", dir=cache_dir))
                try:
                    out = tmp / final.name
                    t0 = time.monotonic()
                    try:
                        run = subprocess.run([compiler, *_CFLAGS, str(source), "-o", str(out)], capture_output=True,
                                             text=True, timeout=max(deadline - t0, 0.1))
                    except subprocess.TimeoutExpired:
                        raise TimeoutError(f"compiling {source.name} took more than {timeout:g} s "
                                           f"(raise {_BUILD_TIMEOUT_ENV})") from None
                    if run.returncode != 0:
                        raise RuntimeError(f"{Path(compiler).name} failed on {source.name}:\n"
                                           + "\n".join(run.stderr.strip().splitlines()[-20:]))
                    os.replace(out, final)
                    compiled = time.monotonic() - t0
                finally:
                    shutil.rmtree(tmp, ignore_errors=True)
    lib = ctypes.CDLL(str(final))
    _declare(lib)
    return lib, {"path": str(final), "lock_wait_s": waited, "compile_s": compiled}


def _declare(lib) -> None:
    i64, dbl, ptr, i32 = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p, ctypes.c_int
    for suffix in ("f64", "f32"):
        getattr(lib, f"forward_{suffix}").argtypes = [i64] * 4 + [ptr] * 6 + [dbl] + [ptr] * 6
        getattr(lib, f"forward_{suffix}").restype = None
        getattr(lib, f"backward_{suffix}").argtypes = [i64] * 4 + [ptr] * 11 + [dbl] + [ptr] * 3
        getattr(lib, f"backward_{suffix}").restype = i32
        getattr(lib, f"viterbi_{suffix}").argtypes = [i64] * 4 + [ptr] * 9
        getattr(lib, f"viterbi_{suffix}").restype = None
        getattr(lib, f"filter_step_{suffix}").argtypes = [ptr] * 5 + [i64, i64, i32, dbl, ptr]
        getattr(lib, f"filter_step_{suffix}").restype = dbl
        getattr(lib, f"predict_{suffix}").argtypes = [ptr] * 4 + [i64, i64, i64, dbl, ptr]
        getattr(lib, f"predict_{suffix}").restype = None
        getattr(lib, f"riccati_{suffix}").argtypes = [i64] * 5 + [ptr] * 6 + [dbl, ptr]
        getattr(lib, f"riccati_{suffix}").restype = i32


_SUFFIX = {torch.float64: "f64", torch.float32: "f32"}


def uses_cpp(*tensors: Tensor) -> bool:
    """Whether the compiled kernels take these tensors: backend not "torch", CPU float32/float64,
    one dtype, no autograd graph wanted."""
    choice = _local.backend
    if choice == "torch":
        return False
    dtype = tensors[0].dtype
    if dtype not in _SUFFIX:
        return False
    for x in tensors:
        if x.dtype != dtype or x.device.type != "cpu":
            return False
        if x.requires_grad and torch.is_grad_enabled():
            return False
    return _compiled(required=choice == "cpp") is not None


def _fn(name: str, dtype: torch.dtype):
    return getattr(_built["lib"], f"{name}_{_SUFFIX[dtype]}")


def _ptr(x: Optional[Tensor]):
    return None if x is None else x.data_ptr()


def _flat(x: Tensor, shape) -> Tensor:
    """x broadcast to ``shape`` as one contiguous buffer (a copy only if needed)."""
    return x.expand(shape).contiguous()


# ------------------------------------------------------------------------------ per-step kernels


def emit_step(pred: Tensor, log_emit_t: Tensor, out: Optional[Tensor] = None):
    """Condition a predicted (K, D) table on one emission and renormalise (paper eq. 14).

    Shift by the best *reachable* emission, ``max_k [log_emit_t(k) + log mass(k)]``, so that the
    table cannot collapse to zero; clamp at :func:`exp_bound` so that an unreachable state (zero
    mass) emitting far above the shift stays an exact zero.

    The per-state mass is summed from the table at every step: carried along instead, its
    rounding error would grow geometrically under the renormalisation.

    Shapes: pred (..., K, D); log_emit_t (..., K); out: optional (..., K, D) buffer for the table.
    Returns the table (..., K, D), its per-state mass (..., K) and ``log p(y_t | y_<t)`` (...,).
    """
    mass = pred.sum(-1)
    shift = (log_emit_t + mass.log()).amax(-1, keepdim=True)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    factor = (log_emit_t - shift).clamp(max=exp_bound(pred.dtype)).exp()
    amass = mass * factor
    norm = amass.sum(-1, keepdim=True)
    safe = torch.where(norm > 0, norm, torch.ones_like(norm))
    if out is None:
        table = pred * (factor / safe).unsqueeze(-1)
    else:
        table = torch.mul(pred, (factor / safe).unsqueeze(-1), out=out)
    return table, amass / safe, (shift + norm.log()).squeeze(-1)


def propagate(table: Tensor, trans: Tensor, dur: Tensor):
    """One step of the residual-time shift register: (k, r) → (k, r-1); (k, 1) → (j, d).

    Shapes: table (..., K, D); trans (..., K, K) probabilities (from, to); dur (..., K, D)
    probabilities. Returns the predicted table (..., K, D) and the entry mass (..., K).
    """
    ending = table[..., 0]
    entry = (ending.unsqueeze(-2) @ trans).squeeze(-2)
    pred = torch.cat([table[..., 1:], torch.zeros_like(table[..., :1])], -1).addcmul_(entry.unsqueeze(-1), dur)
    return pred, entry


def backward_step(beta: Tensor, scale: Tensor, entry_next: Tensor, trans: Tensor, dur: Tensor, dur_acc: Tensor):
    """One step of the scaled backward pass, t+1 → t, on the residual-time table.

    ``w(j, r) = β_{t+1}(j, r) · scale(j)`` with ``scale = exp(log_emit_{t+1} - log c_{t+1})`` is
    the weight of (j, r) at t+1 (its emission over the forward normaliser); it is never formed,
    only used: ``u(j) = Σ_r p_j(r) w(j, r)``, the weight of entering j at t+1, gives
    ``β_t(k, 1) = Σ_j trans[k, j] u(j)``, and ``β_t(k, r) = w(k, r-1)`` for r ≥ 2. Adds
    ``entry_{t+1}(j) w(j, r)`` to the duration sums ``dur_acc`` in place.

    Shapes: beta, dur, dur_acc (..., K, D); scale, entry_next (..., K); trans (..., K, K).
    Returns the new beta (..., K, D) and u (..., K).
    """
    u = scale * (beta * dur).sum(-1)
    dur_acc.addcmul_((entry_next * scale).unsqueeze(-1), beta)
    new_beta = torch.empty_like(beta)
    new_beta[..., 0] = (trans @ u.unsqueeze(-1)).squeeze(-1)
    torch.mul(beta[..., :-1], scale.unsqueeze(-1), out=new_beta[..., 1:])
    return new_beta, u


def viterbi_step(delta: Tensor, log_exit: Tensor, log_cont: Tensor, log_trans: Tensor, log_emit_t: Tensor):
    """One max-product step over the elapsed-time table ``(k, e)`` (log space).

    Shapes: delta, log_exit (..., K, D); log_cont (..., K, D-1); log_trans (..., K, K);
    log_emit_t (..., K). Returns the new delta (..., K, D), the best "from" state of each entry
    (..., K) and that state's best elapsed time (..., K), both int64.
    """
    exit_score, exit_e = (delta + log_exit).max(-1)  # best elapsed time to leave each state
    enter, arg_k = (exit_score.unsqueeze(-1) + log_trans).max(-2)  # over "from"
    new_delta = torch.cat([enter.unsqueeze(-1), delta[..., :-1] + log_cont], -1) + log_emit_t.unsqueeze(-1)
    return new_delta, arg_k, exit_e.gather(-1, arg_k)


# ------------------------------------------------------------------------------ duration band


class DurationBand(NamedTuple):
    """Output of :func:`duration_band`.

    log_dur (..., K, W) the duration table cut to the common width W = max widths, ``-inf``
    beyond each state's own width; widths (..., K) int64 in 1..W, each state's band.
    """

    log_dur: Tensor
    widths: Tensor


def duration_band(log_dur: Tensor, tol: Optional[float] = None) -> DurationBand:
    """Each state's band of durations with non-negligible probability, and the table cut to it.

    State k keeps the durations up to its width ``W_k``, the longest ``d`` with
    ``p_k(d) ≥ tol · max_d p_k(d)``; longer durations get probability zero, and the table is cut
    to the largest width (the compiled loops can also stop at each state's own width, see
    :func:`forward_pass`). Only the upper end is cut: a residual-time table must hold every
    ``r ≤ W_k`` whatever the shortest duration, so a lower bound would save little.

    ``tol=None`` is ``finfo(log_dur.dtype).tiny`` (``log tol = −exp_bound(dtype)``, see
    :func:`exp_bound`): the dropped probabilities lie below the dtype's normal range relative to
    the state's peak, where the compiled kernels flush them to zero anyway, so the band is exact
    to the dtype (for a Gaussian duration of standard deviation σ, ±37.6σ around the mean in
    float64). ``tol=0`` keeps the
    full table (widths Dmax). Shapes: log_dur (..., K, Dmax) → :class:`DurationBand`.
    """
    if tol is None:
        log_tol = -exp_bound(log_dur.dtype)
    elif isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0 <= tol < 1:
        raise ValueError(f"duration_tol must be None or a number in [0, 1); got {tol!r}")
    else:
        log_tol = math.log(tol) if tol > 0 else -math.inf
    D = log_dur.shape[-1]
    if log_tol == -math.inf:
        return DurationBand(log_dur, torch.full(log_dur.shape[:-1], D, dtype=torch.long, device=log_dur.device))
    peak = log_dur.amax(-1, keepdim=True)
    # a state without any finite entry keeps its table (it is never entered anyway)
    keep = (log_dur >= peak + log_tol) | ~torch.isfinite(peak)
    d = torch.arange(1, D + 1, device=log_dur.device)
    widths = torch.where(keep, d, 0).amax(-1)
    W = int(widths.max()) if widths.numel() else D
    cut = log_dur[..., :W]
    if bool((widths < W).any()):
        cut = torch.where(d[:W] <= widths.unsqueeze(-1), cut, torch.full_like(cut, -math.inf))
    return DurationBand(cut, widths)


# ------------------------------------------------------------------------------ loops over time


class ForwardPass(NamedTuple):
    """Output of :func:`forward_pass` (batch dims ``...`` flattened or not, as given).

    alpha (..., T, K, D) normalised tables, or None when not asked for (compiled path);
    alpha0 (..., T, K) their column r = 1; probs (..., T, K) filtered state probabilities;
    entry (..., T, K) entry mass given y_<t (init at t = 0); log_c (..., T) log normalisers,
    zero at padding; last (..., K, D) each sequence's last live table. Values at padded steps are
    not meaningful (the compiled path leaves them zero).
    """

    alpha: Optional[Tensor]
    alpha0: Tensor
    probs: Tensor
    entry: Tensor
    log_c: Tensor
    last: Tensor


def forward_pass(init: Tensor, trans: Tensor, dur: Tensor, log_emit: Tensor, lengths: Optional[Tensor],
                 tables: bool = True, widths: Optional[Tensor] = None) -> ForwardPass:
    """Scaled forward pass over the (K, D) residual-time table (:func:`emit_step` then
    :func:`propagate` per step).

    Shapes: init (..., K), trans (..., K, K), dur (..., K, D) probabilities and log_emit (..., T, K),
    all with the full batch shape; lengths (...,) or None. ``tables=False`` lets the compiled path
    skip the (..., T, K, D) tables (the torch path always returns them). ``widths`` (..., K) int64
    in 1..D (:func:`duration_band`), or None: ``dur`` must be zero beyond each state's width;
    the compiled loops then stop there (the torch path needs no hint: the zeros are exact).
    """
    if uses_cpp(init, trans, dur, log_emit):
        return _forward_cpp(init, trans, dur, log_emit, lengths, tables, widths)
    return _forward_torch(init, trans, dur, log_emit, lengths)


def _forward_torch(init, trans, dur, log_emit, lengths):
    T = log_emit.shape[-2]
    batch = log_emit.shape[:-2]
    K, D = dur.shape[-2:]
    grad = torch.is_grad_enabled() and any(x.requires_grad for x in (init, trans, dur, log_emit))
    if grad:
        tables, entries, log_cs, masses = [], [init], [], []
    else:
        # time-major storage: the table written at each step is one contiguous block
        alpha_tm = log_emit.new_empty(T, *batch, K, D)
        alpha = alpha_tm.movedim(0, -3)
        entry = log_emit.new_empty(*batch, T, K)
        probs = log_emit.new_empty(*batch, T, K)
        log_c = log_emit.new_empty(*batch, T)
        entry[..., 0, :] = init
    pred = init.unsqueeze(-1) * dur
    for t in range(T):
        a, m, lc = emit_step(pred, log_emit[..., t, :], out=None if grad else alpha_tm[t])
        if grad:
            tables.append(a)
            log_cs.append(lc)
            masses.append(m)
        else:
            log_c[..., t] = lc
            probs[..., t, :] = m
        if t + 1 < T:
            pred, s = propagate(a, trans, dur)
            if grad:
                entries.append(s)
            else:
                entry[..., t + 1, :] = s
    if grad:
        alpha, entry, log_c = torch.stack(tables, -3), torch.stack(entries, -2), torch.stack(log_cs, -1)
        probs = torch.stack(masses, -2)
    if lengths is None:
        return ForwardPass(alpha, alpha[..., 0], probs, entry, log_c, alpha[..., -1, :, :])
    live = torch.arange(T, device=log_emit.device) < lengths.unsqueeze(-1)
    log_c = torch.where(live, log_c, torch.zeros_like(log_c))
    idx = (lengths - 1)[..., None, None, None].expand(*batch, 1, K, D)
    return ForwardPass(alpha, alpha[..., 0], probs, entry, log_c, alpha.gather(-3, idx).squeeze(-3))


def _lengths_flat(lengths, batch, T, device):
    if lengths is None:
        return torch.full((max(1, math.prod(batch)),), T, dtype=torch.long, device=device)
    return lengths.reshape(-1).to(torch.long).contiguous()


def _widths_flat(widths, batch, K, D):
    """(B, K) contiguous int64 widths for the compiled loops, or None for the full table."""
    if widths is None:
        return None
    w = widths.expand(*batch, K).reshape(-1, K).to(torch.long).contiguous()
    if w.numel() and (int(w.min()) < 1 or int(w.max()) > D):
        raise ValueError(f"widths must lie in 1..D = {D}; got values from {int(w.min())} to {int(w.max())}")
    return w


def _forward_cpp(init, trans, dur, log_emit, lengths, tables, widths=None):
    T, K = log_emit.shape[-2:]
    D = dur.shape[-1]
    batch = log_emit.shape[:-2]
    B = math.prod(batch)
    init_f = _flat(init, (*batch, K)).reshape(B, K)
    trans_f = _flat(trans, (*batch, K, K)).reshape(B, K, K)
    dur_f = _flat(dur, (*batch, K, D)).reshape(B, K, D)
    emit_f = _flat(log_emit, (*batch, T, K)).reshape(B, T, K)
    lens = _lengths_flat(lengths, batch, T, log_emit.device)
    wid = _widths_flat(widths, batch, K, D)
    new = log_emit.new_empty
    alpha = new(B, T, K, D) if tables else None
    alpha0, probs, entry, log_c, last = new(B, T, K), new(B, T, K), new(B, T, K), new(B, T), new(B, K, D)
    _fn("forward", log_emit.dtype)(B, T, K, D, _ptr(init_f), _ptr(trans_f), _ptr(dur_f), _ptr(emit_f), _ptr(lens),
                                   _ptr(wid), exp_bound(log_emit.dtype), _ptr(alpha), _ptr(alpha0), _ptr(probs),
                                   _ptr(entry), _ptr(log_c), _ptr(last))
    shape = lambda x, *tail: x.view(*batch, *tail)  # noqa: E731
    return ForwardPass(None if alpha is None else shape(alpha, T, K, D), shape(alpha0, T, K), shape(probs, T, K),
                       shape(entry, T, K), shape(log_c, T), shape(last, K, D))


def backward_pass(fw: ForwardPass, log_emit: Tensor, init: Tensor, trans: Tensor, dur: Tensor, beta_end: Tensor,
                  lengths: Optional[Tensor], masked: bool, widths: Optional[Tensor] = None):
    """Backward pass matching :func:`forward_pass` (:func:`backward_step` per step).

    Returns ``gamma`` (..., T, K) state marginals (not yet masked at padding), ``exit_next``
    (..., T, K) the weight u_t of entering each state at t, and ``dur_acc`` (..., K, D) the
    duration sums (times ``dur`` they are the expected durations).

    Unmasked (the fast pass), the marginals come from segment starts and ends,
    ``γ_t = Σ_{s≤t} start_s − Σ_{s<t} end_s``, and only the tables' first column is read. Masked
    (the exact fallback, needs ``fw.alpha``), every backward entry facing a zero forward entry is
    zeroed (unreachable entries may carry backward weights that overflow) and γ is summed from the
    tables. ``widths``: as in :func:`forward_pass` (the compiled path leaves ``dur_acc`` zero
    beyond each width, the torch path fills it; times ``dur`` both give zero there).
    """
    if masked and fw.alpha is None:
        raise ValueError("the masked backward pass needs the forward tables (forward_pass(..., tables=True))")
    if uses_cpp(log_emit, init, trans, dur, beta_end):
        return _backward_cpp(fw, log_emit, init, trans, dur, beta_end, lengths, masked, widths)
    return _backward_torch(fw, log_emit, init, trans, dur, beta_end, lengths, masked)


def _backward_torch(fw, log_emit, init, trans, dur, beta_end, lengths, masked):
    alpha, entry, log_c = fw.alpha, fw.entry, fw.log_c
    T, K = log_emit.shape[-2:]
    batch = log_emit.shape[:-2]
    bound = exp_bound(log_emit.dtype)
    exit_next = log_emit.new_zeros(*batch, T, K)
    ends = log_emit.new_zeros(*batch, T, K)
    gamma = log_emit.new_zeros(*batch, T, K) if masked else None
    dur_acc = torch.zeros_like(dur.expand(*batch, *dur.shape[-2:]))
    beta = beta_end
    alpha0 = fw.alpha0
    if masked:
        beta = torch.where(alpha[..., T - 1, :, :] > 0, beta_end, torch.zeros_like(beta_end))
        gamma[..., T - 1, :] = (alpha[..., T - 1, :, :] * beta).sum(-1)
    ends[..., T - 1, :] = alpha0[..., T - 1, :] * beta[..., 0]
    first_end = int(lengths.min()) - 1 if lengths is not None else T - 1
    for t in range(T - 2, -1, -1):
        scale = (log_emit[..., t + 1, :] - log_c[..., t + 1, None]).clamp(max=bound).exp()
        if lengths is not None:
            scale = scale * (t + 1 < lengths).unsqueeze(-1)
        beta, u = backward_step(beta, scale, entry[..., t + 1, :], trans, dur, dur_acc)
        exit_next[..., t + 1, :] = u
        if t >= first_end:  # some sequence ends at or before t: it restarts from its end condition
            beta = torch.where((t >= lengths - 1)[..., None, None], beta_end, beta)
        if masked:
            a_t = alpha[..., t, :, :]
            beta.masked_fill_(a_t == 0, 0.0)
            gamma[..., t, :] = (a_t * beta).sum(-1)
        ends[..., t, :] = alpha0[..., t, :] * beta[..., 0]
    scale0 = (log_emit[..., 0, :] - log_c[..., 0, None]).clamp(max=bound).exp()
    w0 = beta * scale0.unsqueeze(-1)
    dur_acc = dur_acc + init.unsqueeze(-1) * w0
    if not masked:
        starts = entry * exit_next
        starts[..., 0, :] = init * (w0 * dur).sum(-1)
        # rounding can leave a marginal a hair below zero
        gamma = (starts.cumsum(-2) - (ends.cumsum(-2) - ends)).clamp_(min=0.0)
    return gamma, exit_next, dur_acc


def _backward_cpp(fw, log_emit, init, trans, dur, beta_end, lengths, masked, widths=None):
    T, K = log_emit.shape[-2:]
    D = dur.shape[-1]
    batch = log_emit.shape[:-2]
    B = math.prod(batch)
    flat = lambda x, *tail: _flat(x, (*batch, *tail)).reshape(B, *tail)  # noqa: E731
    alpha = flat(fw.alpha, T, K, D) if masked else None
    lens = _lengths_flat(lengths, batch, T, log_emit.device)
    new = log_emit.new_empty
    gamma, exit_next, dur_acc = new(B, T, K), new(B, T, K), new(B, K, D)
    keep = [alpha, flat(fw.alpha0, T, K), flat(fw.entry, T, K), flat(fw.log_c, T), flat(log_emit, T, K), flat(init, K),
            flat(trans, K, K), flat(dur, K, D), flat(beta_end, K, D), lens,
            _widths_flat(widths, batch, K, D)]  # alive until the call returns
    _fn("backward", log_emit.dtype)(B, T, K, D, *map(_ptr, keep), exp_bound(log_emit.dtype), _ptr(gamma),
                                    _ptr(exit_next), _ptr(dur_acc))
    return gamma.view(*batch, T, K), exit_next.view(*batch, T, K), dur_acc.view(*batch, K, D)


def viterbi_pass(log_init_surv: Tensor, log_trans: Tensor, log_exit: Tensor, log_cont: Tensor, log_emit: Tensor,
                 lengths: Optional[Tensor]):
    """Max-product forward pass (:func:`viterbi_step` per step) with back-pointers.

    Shapes: log_init_surv (..., K) = log init + log S(1) ; log_trans (..., K, K); log_exit
    (..., K, D); log_cont (..., K, D-1); log_emit (..., T, K), all with the full batch shape.
    Returns the last live delta (..., K, D) and the back-pointers prev_k, prev_e (..., T, K).
    """
    T, K = log_emit.shape[-2:]
    D = log_exit.shape[-1]
    batch = log_emit.shape[:-2]
    if uses_cpp(log_init_surv, log_trans, log_exit, log_cont, log_emit):
        B = math.prod(batch)
        flat = lambda x, *tail: _flat(x, (*batch, *tail)).reshape(B, *tail)  # noqa: E731
        delta = log_emit.new_empty(B, K, D)
        prev_k = torch.empty(B, T, K, dtype=torch.long)
        prev_e = torch.empty(B, T, K, dtype=torch.long)
        keep = [flat(log_init_surv, K), flat(log_trans, K, K), flat(log_exit, K, D), flat(log_cont, K, D - 1),
                flat(log_emit, T, K), _lengths_flat(lengths, batch, T, None)]  # alive until the call returns
        _fn("viterbi", log_emit.dtype)(B, T, K, D, *map(_ptr, keep), _ptr(delta), _ptr(prev_k), _ptr(prev_e))
        return delta.view(*batch, K, D), prev_k.view(*batch, T, K), prev_e.view(*batch, T, K)
    delta = torch.full((*batch, K, D), float("-inf"), dtype=log_emit.dtype, device=log_emit.device)
    delta[..., 0] = log_init_surv + log_emit[..., 0, :]
    prev_k = torch.zeros(*batch, T, K, dtype=torch.long, device=log_emit.device)
    prev_e = torch.zeros(*batch, T, K, dtype=torch.long, device=log_emit.device)
    for t in range(1, T):
        new_delta, arg_k, arg_e = viterbi_step(delta, log_exit, log_cont, log_trans, log_emit[..., t, :])
        if lengths is not None:
            new_delta = torch.where((t < lengths)[..., None, None], new_delta, delta)
        delta = new_delta
        prev_k[..., t, :] = arg_k
        prev_e[..., t, :] = arg_e
    return delta, prev_k, prev_e


# ------------------------------------------------------------------------------ online


def filter_step(table: Optional[Tensor], init: Tensor, trans: Tensor, dur: Tensor, log_emit_t: Tensor):
    """One online filter step for one stream: :func:`propagate` (or the initial table when
    ``table`` is None) then :func:`emit_step`.

    Shapes: table (K, D) or None; init (K,), trans (K, K), dur (K, D) probabilities;
    log_emit_t (K,). Returns the new table (K, D) (a new tensor), probs (K,) and the
    log-increment (a Python float).

    A leading batch of B streams (each with its own tables: the policy's batch of situations):
    table (B, K, D) or None, init (B, K), trans (B, K, K), dur (B, K, D), log_emit_t (B, K);
    returns the tables (B, K, D), probs (B, K) and the log-increments as a (B,) tensor. The
    compiled path runs the one-stream kernel on each stream's slice of one buffer (the same
    numbers as B single calls); the torch path is the same operations broadcast over the batch.
    """
    if dur.dim() == 3:
        return _filter_step_batch(table, init, trans, dur, log_emit_t)
    if uses_cpp(trans, dur, log_emit_t) and trans.is_contiguous() and dur.is_contiguous():
        K, D = dur.shape
        new = torch.empty_like(dur) if table is None else table.clone()
        probs = torch.empty_like(log_emit_t)
        le, init = log_emit_t.contiguous(), init.contiguous()
        inc = _fn("filter_step", dur.dtype)(_ptr(new), _ptr(init), _ptr(trans), _ptr(dur), _ptr(le), K, D,
                                            int(table is None), exp_bound(dur.dtype), _ptr(probs))
        return new, probs, inc
    pred = init.unsqueeze(-1) * dur if table is None else propagate(table, trans, dur)[0]
    new, probs, inc = emit_step(pred, log_emit_t)
    return new, probs, float(inc)


def _filter_step_batch(table: Optional[Tensor], init: Tensor, trans: Tensor, dur: Tensor, log_emit_t: Tensor):
    """:func:`filter_step` over a leading batch (B, K, D) (see there)."""
    Bn, K, D = dur.shape
    for name, value, shape in (("table", table, (Bn, K, D)), ("init", init, (Bn, K)), ("trans", trans, (Bn, K, K)),
                               ("log_emit_t", log_emit_t, (Bn, K))):
        if value is not None and tuple(value.shape) != shape:  # the compiled path reads exactly these buffers
            raise ValueError(f"{name} has shape {tuple(value.shape)}; expected {shape} for dur {tuple(dur.shape)}")
    if uses_cpp(trans, dur, log_emit_t):
        new = torch.empty_like(dur) if table is None else table.contiguous().clone()
        probs = torch.empty_like(log_emit_t, memory_format=torch.contiguous_format)
        keep = [init.contiguous(), trans.contiguous(), dur.contiguous(), log_emit_t.contiguous()]
        step, bound, first = _fn("filter_step", dur.dtype), exp_bound(dur.dtype), int(table is None)
        size = dur.element_size()
        tab, ini, tra, du, le, pr = (_ptr(new), *map(_ptr, keep), _ptr(probs))
        inc = [step(tab + b * K * D * size, ini + b * K * size, tra + b * K * K * size, du + b * K * D * size,
                    le + b * K * size, K, D, first, bound, pr + b * K * size) for b in range(Bn)]
        return new, probs, torch.tensor(inc, dtype=dur.dtype)
    pred = init.unsqueeze(-1) * dur if table is None else propagate(table, trans, dur)[0]
    return emit_step(pred, log_emit_t)


def prediction_tables(table: Tensor, dur: Tensor, surv: Tensor, horizon: int):
    """The filtered table and duration table cut to what a ``horizon``-step prediction can see.

    Residual times and durations longer than the horizon end after it, so they are lumped into
    one last column (``W = horizon + 1`` when ``Dmax > horizon``): the state marginals of every
    predicted step stay exact. Shapes: table, dur, surv (..., K, D) with surv(d) = P(duration ≥ d);
    returns table (..., K, W), dur (..., K, W), both contiguous.
    """
    D = dur.shape[-1]
    if D <= horizon + 1:
        return table.contiguous(), dur.contiguous()
    W = horizon + 1
    table = torch.cat([table[..., :W - 1], table[..., W - 1:].sum(-1, keepdim=True)], -1)
    dur = torch.cat([dur[..., :W - 1], surv[..., W - 1:W]], -1)
    return table.contiguous(), dur.contiguous()


def predict_steps(table: Tensor, trans: Tensor, dur: Tensor, log_factor: Tensor, horizon: int) -> Tensor:
    """Renewal prediction by the exact recursion: ``horizon`` steps of :func:`propagate` and
    :func:`emit_step` with constant per-state log-factors (paper eq. 12-13).

    Shapes: table (K, W) filtered, trans (K, K), dur (K, W) (e.g. from :func:`prediction_tables`),
    log_factor (K,). Returns (horizon, K): row h-1 = p(z_{t+h} | y_0..y_t, constant factors).
    The table is not changed.

    A leading batch of B streams: table, dur (B, K, W), trans (B, K, K), log_factor (B, K) →
    (B, horizon, K). The compiled path runs the one-stream kernel on each stream's slice of one
    buffer (the same numbers as B single calls); the torch path, this function's plain
    reference, is the same operations broadcast over the batch.
    """
    if uses_cpp(table, trans, dur, log_factor):
        K, W = table.shape[-2:]
        batch = table.shape[:-2]
        out = table.new_empty(*batch, horizon, K)
        keep = [table.contiguous(), trans.contiguous(), dur.contiguous(), log_factor.contiguous()]
        predict, bound = _fn("predict", table.dtype), exp_bound(table.dtype)
        if not batch:
            predict(*map(_ptr, keep), K, W, horizon, bound, _ptr(out))
            return out
        Bn = batch[0]
        for name, value, shape in (("trans", trans, (Bn, K, K)), ("dur", dur, (Bn, K, W)), ("log_factor", log_factor, (Bn, K))):
            if tuple(value.shape) != shape:  # the compiled path reads exactly these buffers
                raise ValueError(f"{name} has shape {tuple(value.shape)}; expected {shape} for table {tuple(table.shape)}")
        size = table.element_size()
        tab, tra, du, fac = map(_ptr, keep)
        o = _ptr(out)
        for b in range(Bn):
            predict(tab + b * K * W * size, tra + b * K * K * size, du + b * K * W * size, fac + b * K * size,
                    K, W, horizon, bound, o + b * horizon * K * size)
        return out
    out = []
    for _ in range(horizon):
        pred, _ = propagate(table, trans, dur)
        table, mass, _ = emit_step(pred, log_factor)
        out.append(mass)
    return torch.stack(out, -2)


# ------------------------------------------------------------------------------ blocked renewal prediction

PREDICT_BLOCK = 34  # steps per block of the renewal prediction (3 blocks for a 100-step horizon)
_CONSTANTS_KEPT = 32  # per-factor block constants kept (least recently used dropped), ~0.6 MB each at K = 8


class _RenewalBlocks(NamedTuple):
    """Constants of the blocked prediction for one block size B (they depend on the durations only)."""

    size: int
    dur: Tensor  # (K, B) p_k(d), d = 1..B (zero beyond Dmax)
    surv: Tensor  # (K, B) S_k(l) = P(d ≥ l), l = 1..B
    exponents: Tensor  # (B + 1,) 0, 1, …, B
    lag_end: Tensor  # (B, B) column of kern[h-1-j] for j < h, else B (a zero slot)
    lag_surv: Tensor  # (B, B) column of S(h-m+1) g^(h-m+1) for m ≤ h, else B


def _renewal_blocks(dur: Tensor, surv: Tensor, B: int) -> _RenewalBlocks:
    D = dur.shape[-1]
    h = torch.arange(B).unsqueeze(-1)
    j = torch.arange(B).unsqueeze(0)
    return _RenewalBlocks(B, F.pad(dur, (0, max(0, B - D)))[:, :B].contiguous(),
                          F.pad(surv, (0, max(0, B - D)))[:, :B].contiguous(), torch.arange(B + 1, dtype=dur.dtype),
                          torch.where(j < h, h - 1 - j, B), torch.where(j <= h, h - j, B))



class BlockedPredictor:
    """The renewal prediction of :func:`predict_steps` (eq. 12-13) solved a block of steps at a
    time: the pure-torch fast path of :class:`~torchhsmm.online.Filter`, whose few large
    operations beat ``horizon`` small steps of Python. :func:`predict_steps` (torch backend) is
    its plain reference: the same numbers to rounding (tests/test_kernels.py holds them together).

    Args:
        trans (R, R) and dur (R, D): the transition and duration probabilities of the table's
            rows (K, or K + E with the ended copies of :mod:`torchhsmm.online`).
        block_size: steps per block (:data:`PREDICT_BLOCK`).

    It keeps the constants that depend on the durations only, and those of the last factors
    (least recently used dropped), between calls: a replanning loop asks for the same factors
    and horizon tick after tick.
    """

    def __init__(self, trans: Tensor, dur: Tensor, block_size: int = PREDICT_BLOCK):
        self._trans = trans
        self._dur = dur
        self._rows, self.max_duration = dur.shape
        # survival S(j) = Σ_{d ≥ j} p(d), j = 1..D, for the state marginals of a prediction
        self.surv = self._surv = dur.flip(-1).cumsum(-1).flip(-1)
        self._trans_t = trans.T.contiguous()
        self._neg_trans_t = -self._trans_t  # [a, c] = −p(c → a)
        self.block_size = block_size
        tiny = torch.finfo(dur.dtype).tiny
        self._band = (tiny ** (1 / 3), tiny ** (-1 / 3))  # 1e±102 in float64, 1e±12 in float32
        self._blocks: Dict[int, _RenewalBlocks] = {}
        self._hankels: Dict[Tuple[int, int], Tensor] = {}
        self._gather_indices: Dict[Tuple[str, int, int], Tensor] = {}
        self._constants: "OrderedDict[Tuple[int, ...], Tuple[Tensor, ...]]" = OrderedDict()  # _block_constants
        self._drifts: Dict[Tuple[int, int, int], int] = {}  # see predict
        self._constants_for: Optional[Tensor] = None

    def _blocks_for(self, size: int) -> _RenewalBlocks:
        blocks = self._blocks.get(size)
        if blocks is None:
            blocks = self._blocks[size] = _renewal_blocks(self._dur, self._surv, size)
        return blocks

    def _durations_to(self, width: int) -> Tensor:
        """(K, width + 1): p(1) … p(width), then the tail S(width + 1) = P(d > width)."""
        dur = F.pad(self._dur, (0, max(0, width - self.max_duration)))[:, :width]
        surv = F.pad(self._surv, (0, max(0, width + 1 - self.max_duration)))
        return torch.cat([dur, surv[:, width:width + 1]], -1)

    def _hankel(self, B: int, width: int) -> Tensor:
        """(K, width + 1, B): p(B − m + r) for a segment entered at block step m = 1..B with residual
        r = 1..width after the block, then the tail S(B − m + width + 1) = P(residual > width) (cached)."""
        hankel = self._hankels.get((B, width))
        if hankel is None:
            D = self.max_duration
            m = torch.arange(1, B + 1).unsqueeze(-1)
            dur = F.pad(self._dur, (0, max(0, B + width - D)))
            surv = F.pad(self._surv, (0, max(0, B + width + 1 - D)))
            body = dur[:, (B - m) + torch.arange(width)]  # column d - 1 = B - m + r - 1
            hankel = torch.cat([body, surv[:, B - m + width]], -1).transpose(1, 2).contiguous()
            self._hankels[(B, width)] = hankel
        return hankel

    def _block_constants(self, blk: _RenewalBlocks, log_factor: Tensor, ref: int, drift: int, n: int):
        """What a block needs besides the table, for factors g = e / e_ref · exp(−drift) (cached).

        Returns powers (K, B + 1) = g^0 … g^B; the n·K × n·K system whose strict lower part holds
        the blocks −diag(p(l) g^l) Aᵀ at lag l (layout (h, a, j, c)); the survival Toeplitz
        (K, n, n) S(h−m+1) g^(h−m+1); and g^(B−m+1) for m = 1..B. The cache is cleared by
        :meth:`predict` whenever the factors change.
        """
        key = (ref, drift, blk.size, n)
        constants = self._constants.get(key)
        if constants is not None:
            self._constants.move_to_end(key)
            return constants
        K = self._rows
        powers = ((log_factor - (log_factor[ref] + drift)).unsqueeze(-1) * blk.exponents).exp()
        g = powers[:, 1:]
        kern = F.pad(blk.dur * g, (0, 1))  # (K, B + 1): p(d) g^d for d = 1..B, then a zero slot
        blocks = kern.unsqueeze(-1) * self._neg_trans_t.unsqueeze(1)  # (K, B + 1, K): [a, l, c]
        system = blocks.view(-1).index_select(0, self._gather_index("system", blk, n)).view(n * K, n * K)
        survival = F.pad(blk.surv * g, (0, 1))  # (K, B + 1): S(l) g^l for l = 1..B, then a zero slot
        toeplitz = survival.view(-1).index_select(0, self._gather_index("survival", blk, n)).view(K, n, n)
        constants = (powers, system, toeplitz, g.flip(-1))
        self._constants[key] = constants
        if len(self._constants) > _CONSTANTS_KEPT:
            self._constants.popitem(last=False)
        return constants

    def _gather_index(self, name: str, blk: _RenewalBlocks, n: int) -> Tensor:
        """Flat gather indices (cached; index_select is much faster than advanced indexing here).

        "system": into the (K, B + 1, K) lag blocks [a, l, c], giving the (h, a, j, c) layout;
        "survival": into the (K, B + 1) survival powers [k, l], giving (k, h, m).
        """
        index = self._gather_indices.get((name, blk.size, n))
        if index is None:
            K, L = self._rows, blk.size + 1
            k = torch.arange(K)
            if name == "system":
                lag = blk.lag_end[:n, :n].view(n, 1, n, 1)
                index = (k.view(1, K, 1, 1) * L + lag) * K + k.view(1, 1, 1, K)
            else:
                index = k.view(K, 1, 1) * L + blk.lag_surv[:n, :n]
            index = self._gather_indices[(name, blk.size, n)] = index.reshape(-1)
        return index

    def predict(self, table: Tensor, log_factor: Tensor, H: int) -> Tensor:
        """Renewal form of the prediction, solved ``block_size`` steps at a time.

        Shapes: table (R, D) filtered residual-time table; log_factor (R,) constant per-row
        log-factors; returns (H, R), row h-1 = the row probabilities h steps ahead (what
        :func:`predict_steps` returns on the same table). The table is not changed.

        With constant per-state emission factors e_k, a segment of state k lasting d steps carries
        p_k(d) e_k^d. Inside a block of B steps the masses of segments ending at each step solve
        one unit lower-triangular system of size B·K (ends = pending + Σ kern ∘ Aᵀ ends); the
        state marginals follow from the survival function, and the residual-time table after the
        block (renormalised) starts the next one. Only residual times within the rest of the
        horizon are kept one by one; a last column sums the longer ones.

        Range. The factors of a block are taken relative to its most probable state. The block's
        unnormalised totals must stay within 1e±102 in float64 (the middle third of the exponent
        range), so that a mass 1e-200 times smaller than the dominant one, which may become the
        dominant one later, is kept. The factors are also divided by exp(drift) per step, the
        drift that kept the same block in range at the previous call (0 at first). A block
        outside the band is redone once with the drift corrected by its mean decay per step,
        then halved; at size 1, one exact step of the filter recursion (eq. 14) is taken.
        """
        if self._constants_for is None or not torch.equal(self._constants_for, log_factor):
            self._constants.clear()
            self._constants_for = log_factor.clone()
        # (K, H + 1): residual times 1..H one by one, then all longer ones summed
        D = self.max_duration
        if D > H:
            table = torch.cat([table[:, :H], table[:, H:].sum(-1, keepdim=True)], -1)
        else:
            table = F.pad(table, (0, H + 1 - D))
        out = []
        done, size = 0, min(self.block_size, H)
        while done < H:
            n = min(size, H - done)
            blk, more = self._blocks_for(size), done + n < H
            ref = int(table.sum(-1).argmax())
            key = (done, size, ref)
            drift = self._drifts.get(key, 0)  # what kept this block in range last time (ticks are alike)
            probs, next_table, total = self._renewal_block(blk, table, log_factor, ref, drift, n, more)
            if not self._in_band(total):
                last = float(total[n - 1])
                usable = 0 < last < math.inf
                if usable:
                    drift += round(math.log(last) / n)
                    probs, next_table, total = self._renewal_block(blk, table, log_factor, ref, drift, n, more)
                if not usable or not self._in_band(total):
                    if size > 1:
                        size = (size + 1) // 2
                        continue
                    probs, next_table = self._exact_step(table, log_factor)
                else:
                    self._drifts[key] = drift
            out.append(probs)
            table = next_table
            done += n
        return (torch.cat(out, -1) if len(out) > 1 else out[0]).T.contiguous()

    def _in_band(self, total: Tensor) -> bool:
        low, high = torch.aminmax(total)
        return self._band[0] <= float(low) and float(high) <= self._band[1]  # False for NaN

    def _renewal_block(self, blk: _RenewalBlocks, table: Tensor, log_factor: Tensor, ref: int, drift: int, n: int,
                       more: bool):
        """n ≤ B predicted steps from ``table`` (K, R + 1), R ≥ n the steps left in the horizon, as
        probabilities (K, n); if ``more`` (then n = B), the renormalised table (K, R − B + 1) after
        the block (else None); and the unnormalised totals of both, whose range shows whether the
        block kept its precision."""
        K = self._rows
        powers, system, toeplitz, g_rev = self._block_constants(blk, log_factor, ref, drift, n)
        pending = (table[:, :n] * powers[:, :n]).T.reshape(n * K, 1)  # segments of the table ending at h
        ends = torch.linalg.solve_triangular(system, pending, upper=False, unitriangular=True)
        starts = self._trans_t @ ends.view(n, K).T  # (K, n): mass entering each state at step m
        running = table.flip(-1).cumsum(-1).flip(-1)  # column h: Σ_{r > h} table(k, r), still running at h
        mass = torch.baddbmm((running[:, 1:n + 1] * powers[:, 1:n + 1]).unsqueeze(-1), toeplitz,
                             starts.unsqueeze(-1)).squeeze(-1)
        total = mass.sum(0)
        probs = mass / total
        if not more:
            return probs, None, total
        # table after the block: segments entered in it, and the pending ones shifted by B steps
        after = torch.bmm(self._hankel(n, table.shape[-1] - 1 - n), (starts * g_rev).unsqueeze(-1)).squeeze(-1)
        after += table[:, n:] * powers[:, n:]
        after_total = after.sum()
        return probs, after / after_total, torch.cat([total, after_total.unsqueeze(0)])

    def _exact_step(self, table: Tensor, log_factor: Tensor):
        """One step of the filter recursion (eq. 14) on a (K, R + 1) table whose last column sums
        residual times > R: the range-safe fallback of :meth:`predict`."""
        width = table.shape[-1] - 2  # exact residual times after the step
        # propagate with durations cut at the new width (a zero column makes the table one shorter)
        pred = propagate(table, self._trans, F.pad(self._durations_to(width), (0, 1)))[0][:, :-1]
        new, mass, _ = emit_step(pred, log_factor)
        return mass.unsqueeze(-1), new
# ------------------------------------------------------------------------------------ LQT


def riccati_sweep(targets: Tensor, Q: Tensor, Ft: Tensor, step_R: Tensor, step_shift: Tensor, m: int,
                  q_factor: Optional[Tensor] = None) -> tuple[Tensor, int]:
    """The compiled one-step Riccati recursion of :class:`torchhsmm.lqt.LQTSolver` (eq. 15-17).

    Only the "cpp" path: the torch reference is ``LQTSolver._solve_flat`` (``block_size=1``
    performs the same operations in the same order; any block size agrees to rounding), which
    calls this when :func:`uses_cpp` accepts the tensors. Shapes: targets (Bt, T, n); Q (Bt, T, r, r),
    r ∈ {n, n/2}; Ft (N, n1), step_R, step_shift (N, N) from ``LQTSolver._structure(1)``
    (n1 = n + 1, N = m + n1); q_factor: None (Q is factored here) or lower Cholesky-like factors
    (Bt, T, r, r) of Q. Returns gains K̃ (Bt, T, m, n1) with u = −K̃ [x; 1] and a status: 0, 1 when
    some Q is not positive definite and q_factor is None (nothing computed: pass a factor), 2 when
    the recursion lost positive definiteness (the gains then hold NaN).
    """
    Bt, T, n = targets.shape
    r = Q.shape[-1]
    gains = targets.new_empty(Bt, T, m, n + 1)
    keep = [targets.contiguous(), Q.contiguous(), None if q_factor is None else q_factor.contiguous(),
            Ft.contiguous(), step_R.contiguous(), step_shift.contiguous()]
    status = _fn("riccati", targets.dtype)(Bt, T, n, m, r, *map(_ptr, keep), torch.finfo(targets.dtype).eps ** 0.25,
                                           _ptr(gains))
    return gains, status
