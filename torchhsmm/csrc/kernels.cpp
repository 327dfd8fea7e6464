// Compiled per-step kernels of torchhsmm.kernels (the "cpp" backend).
//
// Plain C++ on raw, contiguous buffers (no torch headers: the build takes seconds). Each function
// is the fused loop over time of a recursion whose plain reference is the pure-torch code in
// torchhsmm/kernels.py (riccati: torchhsmm/lqt.py LQTSolver); tests/test_kernels.py and
// tests/test_lqt.py hold the two together. Every function exists for double (suffix _f64) and
// float (_f32). Batches are flattened to B independent sequences.
//
// Shapes (row-major): init (B,K); trans (B,K,K) from,to; dur (B,K,D); log_emit (B,T,K);
// lengths (B,) int64 in 1..T. The bound `cap` on exponents is kernels.exp_bound(dtype).
// widths (B,K) int64 in 1..D, or nullptr for D: the duration band of each state
// (kernels.duration_widths). Durations and residual times beyond a state's width have zero
// probability, so the forward and backward loops stop there (entries beyond stay zero).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>
#if defined(__SSE2__)
#include <xmmintrin.h>
#endif

namespace {

// Subnormal numbers (below finfo.tiny) flushed to zero while a kernel runs: they are weights
// below the dtype's normal range, which the scaled recursions drop anyway, and arithmetic on
// them is about a hundred times slower (Gaussian duration tails produce them). The control
// register is per thread and shared with the caller (Python's own float arithmetic), so the
// caller's value is restored by the destructor: on every return path, also when unwinding.
// Every exported function below holds one for its whole body (tests/test_kernel_build.py).
struct FlushSubnormals {
#if defined(__SSE2__)
  unsigned int saved = _mm_getcsr();
  FlushSubnormals() { _mm_setcsr(saved | 0x8040u); }  // FTZ | DAZ
  ~FlushSubnormals() { _mm_setcsr(saved); }
#else
  FlushSubnormals() = default;  // no such register here: nothing changed, nothing to restore
#endif
  FlushSubnormals(const FlushSubnormals&) = delete;
  FlushSubnormals& operator=(const FlushSubnormals&) = delete;
};

// The per-state factors of the emission step (emit without touching the table): factor(k) becomes
// exp(le(k) - shift) / norm, so that table = pred * factor; writes probs (K); returns log c.
template <typename S>
S scales(const S* mass, const S* le, S cap, int64_t K, S* probs, S* factor) {
  const S ninf = -std::numeric_limits<S>::infinity();
  S shift = ninf;
  for (int64_t k = 0; k < K; ++k) {
    S v = le[k] + std::log(mass[k]);
    if (v > shift) shift = v;
  }
  if (!std::isfinite(shift)) shift = 0;
  S norm = 0;
  for (int64_t k = 0; k < K; ++k) {
    S e = le[k] - shift;
    factor[k] = std::exp(e < cap ? e : cap);
    probs[k] = mass[k] * factor[k];
    norm += probs[k];
  }
  S safe = norm > 0 ? norm : S(1);
  for (int64_t k = 0; k < K; ++k) {
    factor[k] /= safe;
    probs[k] /= safe;
  }
  return shift + std::log(norm);
}

// Condition a predicted (K, D) table on one emission and renormalise (kernels.emit_step).
// mass (K) holds the per-state sums of pred on entry; writes table, probs (K); returns log p(y_t|y_<t).
template <typename S>
S emit(const S* pred, const S* mass, const S* le, S cap, int64_t K, int64_t D, S* table, S* probs, S* factor) {
  S log_c = scales(mass, le, cap, K, probs, factor);
  for (int64_t k = 0; k < K; ++k)
    for (int64_t d = 0; d < D; ++d) table[k * D + d] = pred[k * D + d] * factor[k];
  return log_c;
}

// One step of the residual-time shift register (kernels.propagate), fused with the per-state sums.
template <typename S>
void propagate(const S* table, const S* trans, const S* dur, int64_t K, int64_t D, S* pred, S* entry, S* mass) {
  for (int64_t j = 0; j < K; ++j) entry[j] = 0;
  for (int64_t k = 0; k < K; ++k) {
    S e = table[k * D];
    if (e != 0)
      for (int64_t j = 0; j < K; ++j) entry[j] += e * trans[k * K + j];
  }
  for (int64_t k = 0; k < K; ++k) {
    const S* a = table + k * D;
    const S* p = dur + k * D;
    S* out = pred + k * D;
    S en = entry[k], m = 0;
#pragma omp simd reduction(+ : m)
    for (int64_t d = 0; d < D - 1; ++d) {
      out[d] = a[d + 1] + en * p[d];
      m += out[d];
    }
    out[D - 1] = en * p[D - 1];
    mass[k] = m + out[D - 1];
  }
}

// Width of state k's band: widths[k] (at most D), or D without a band.
inline int64_t width(const int64_t* widths, int64_t k, int64_t D) { return widths ? widths[k] : D; }

template <typename S>
void start_table(const S* init, const S* dur, const int64_t* widths, int64_t K, int64_t D, S* pred, S* mass) {
  for (int64_t k = 0; k < K; ++k) {
    S m = 0;
    const int64_t W = width(widths, k, D);
#pragma omp simd reduction(+ : m)
    for (int64_t d = 0; d < W; ++d) {
      pred[k * D + d] = init[k] * dur[k * D + d];
      m += pred[k * D + d];
    }
    mass[k] = m;
  }
}

// Scaled forward pass (kernels.forward_pass). Outputs: alpha0 (B,T,K) column r = 1 of each table,
// probs (B,T,K) filtered state probabilities, entry (B,T,K), log_c (B,T), last (B,K,D), and the
// whole tables alpha (B,T,K,D) when alpha != nullptr. Steps t >= length are zero.
template <typename S>
void forward(int64_t B, int64_t T, int64_t K, int64_t D, const S* init, const S* trans, const S* dur, const S* log_emit,
             const int64_t* lengths, const int64_t* widths, S cap, S* alpha, S* alpha0, S* probs, S* entry, S* log_c,
             S* last) {
  std::vector<S> pred(K * D), next(K * D), mass(K), factor(K);
  std::memset(alpha0, 0, sizeof(S) * B * T * K);
  std::memset(probs, 0, sizeof(S) * B * T * K);
  std::memset(entry, 0, sizeof(S) * B * T * K);
  std::memset(log_c, 0, sizeof(S) * B * T);
  if (alpha) std::memset(alpha, 0, sizeof(S) * B * T * K * D);
  for (int64_t b = 0; b < B; ++b) {
    const S* tr = trans + b * K * K;
    const S* du = dur + b * K * D;
    const S* le = log_emit + b * T * K;
    const int64_t L = lengths[b];
    const int64_t* wb = widths ? widths + b * K : nullptr;
    // entries beyond a state's width are never written for this sequence: they must read zero
    std::fill(pred.begin(), pred.end(), S(0));
    std::fill(next.begin(), next.end(), S(0));
    start_table(init + b * K, du, wb, K, D, pred.data(), mass.data());
    std::memcpy(entry + b * T * K, init + b * K, sizeof(S) * K);
    for (int64_t t = 0; t < L; ++t) {
      S* tab = alpha ? alpha + ((b * T + t) * K) * D : nullptr;
      S* pr = probs + (b * T + t) * K;
      S* a0 = alpha0 + (b * T + t) * K;
      log_c[b * T + t] = scales(mass.data(), le + t * K, cap, K, pr, factor.data());
      for (int64_t k = 0; k < K; ++k) a0[k] = pred[k * D] * factor[k];
      if (t + 1 == L) {
        S* out = last + b * K * D;
        for (int64_t i = 0; i < K * D; ++i) out[i] = pred[i] * factor[i / D];
        if (tab) std::memcpy(tab, out, sizeof(S) * K * D);
        break;
      }
      // the emission step of t fused with the propagation to t+1: one pass over the table
      S* ent = entry + (b * T + t + 1) * K;
      for (int64_t j = 0; j < K; ++j) ent[j] = 0;
      for (int64_t k = 0; k < K; ++k)
        if (a0[k] != 0)
          for (int64_t j = 0; j < K; ++j) ent[j] += a0[k] * tr[k * K + j];
      for (int64_t k = 0; k < K; ++k) {
        const S* p = pred.data() + k * D;
        const S* dk = du + k * D;
        S* q = next.data() + k * D;
        const S f = factor[k], e = ent[k];
        const int64_t W = width(wb, k, D);
        S m = 0;
        if (tab) {
          S* a = tab + k * D;
          a[0] = a0[k];
          for (int64_t d = 0; d < W - 1; ++d) a[d + 1] = p[d + 1] * f;
        }
#pragma omp simd reduction(+ : m)
        for (int64_t d = 0; d < W - 1; ++d) {
          q[d] = p[d + 1] * f + e * dk[d];
          m += q[d];
        }
        q[W - 1] = e * dk[W - 1];
        mass[k] = m + q[W - 1];
      }
      pred.swap(next);
    }
  }
}

// Backward pass on the scaled tables (kernels.backward_pass). Without alpha (the fast pass) the
// state marginals come from segment starts and ends, gamma_t = sum_{s<=t} start_s - sum_{s<t} end_s;
// with alpha (the exact masked fallback) every backward entry facing a zero forward entry is zeroed
// and gamma is summed from the tables. D = 1 (a plain HMM) always uses the direct form.
// Outputs gamma (B,T,K), exit_next (B,T,K), dur_acc (B,K,D). Returns 1 if any output is not finite.
template <typename S>
int backward(int64_t B, int64_t T, int64_t K, int64_t D, const S* alpha, const S* alpha0, const S* entry, const S* log_c,
             const S* log_emit, const S* init, const S* trans, const S* dur, const S* beta_end, const int64_t* lengths,
             const int64_t* widths, S cap, S* gamma, S* exit_next, S* dur_acc) {
  std::vector<S> beta(K * D), nb(K * D), scale(K), starts(T * K), ends(T * K);
  const bool direct = alpha != nullptr || D == 1;
  std::memset(gamma, 0, sizeof(S) * B * T * K);
  std::memset(exit_next, 0, sizeof(S) * B * T * K);
  std::memset(dur_acc, 0, sizeof(S) * B * K * D);
  int bad = 0;
  for (int64_t b = 0; b < B; ++b) {
    const S* tr = trans + b * K * K;
    const S* du = dur + b * K * D;
    const S* le = log_emit + b * T * K;
    const S* lc = log_c + b * T;
    const S* en = entry + b * T * K;
    const S* a0 = alpha0 + b * T * K;
    S* g = gamma + b * T * K;
    S* ex = exit_next + b * T * K;
    S* acc = dur_acc + b * K * D;
    const int64_t L = lengths[b];
    const int64_t* wb = widths ? widths + b * K : nullptr;  // beta beyond a width is never read
    std::memcpy(beta.data(), beta_end + b * K * D, sizeof(S) * K * D);
    std::memset(ends.data(), 0, sizeof(S) * T * K);
    std::memset(starts.data(), 0, sizeof(S) * T * K);
    for (int64_t t = L - 1; t >= 0; --t) {
      if (t < L - 1) {
        // w(j, r) = beta(j, r) scale(j) at t+1: the weight of (j, r) with its emission and the forward scale
        for (int64_t j = 0; j < K; ++j) {
          S e = le[(t + 1) * K + j] - lc[t + 1];
          scale[j] = std::exp(e < cap ? e : cap);
          // one pass over the row: u(j) = scale(j) sum_r p_j(r) beta(j, r), the duration sums, and
          // the shifted row beta_t(j, r + 1) = w(j, r)
          const S* bj = beta.data() + j * D;
          const S* pj = du + j * D;
          S* aj = acc + j * D;
          S* nj = nb.data() + j * D;
          const S w = en[(t + 1) * K + j] * scale[j], sc = scale[j];
          const int64_t W = width(wb, j, D);
          S s = 0;
#pragma omp simd reduction(+ : s)
          for (int64_t d = 0; d < W - 1; ++d) {
            s += bj[d] * pj[d];
            aj[d] += w * bj[d];
            nj[d + 1] = bj[d] * sc;
          }
          s += bj[W - 1] * pj[W - 1];
          aj[W - 1] += w * bj[W - 1];
          ex[(t + 1) * K + j] = sc * s;
        }
        for (int64_t k = 0; k < K; ++k) {
          S s = 0;
          for (int64_t j = 0; j < K; ++j) s += tr[k * K + j] * ex[(t + 1) * K + j];
          nb[k * D] = s;
        }
        beta.swap(nb);
      }
      if (alpha) {
        const S* at = alpha + ((b * T + t) * K) * D;
        for (int64_t k = 0; k < K; ++k) {
          S s = 0;
          const int64_t W = width(wb, k, D);
          for (int64_t d = 0; d < W; ++d) {
            S& v = beta[k * D + d];
            if (at[k * D + d] == 0) v = 0;
            s += at[k * D + d] * v;
          }
          g[t * K + k] = s;
        }
      } else if (D == 1) {
        for (int64_t k = 0; k < K; ++k) {
          if (a0[t * K + k] == 0) beta[k] = 0;
          g[t * K + k] = a0[t * K + k] * beta[k];
        }
      }
      for (int64_t k = 0; k < K; ++k) ends[t * K + k] = a0[t * K + k] * beta[k * D];
    }
    // t = 0: the initial segment starts, weighted by the first emission
    for (int64_t k = 0; k < K; ++k) {
      S e = le[k] - lc[0];
      S sc = std::exp(e < cap ? e : cap);
      S s = 0;
      const int64_t W = width(wb, k, D);
      for (int64_t d = 0; d < W; ++d) {
        S w = beta[k * D + d] * sc;
        acc[k * D + d] += init[b * K + k] * w;
        s += w * du[k * D + d];
      }
      starts[k] = init[b * K + k] * s;
    }
    if (!direct) {
      for (int64_t t = 1; t < L; ++t)
        for (int64_t k = 0; k < K; ++k) starts[t * K + k] = en[t * K + k] * ex[t * K + k];
      for (int64_t k = 0; k < K; ++k) {
        S run = 0;
        for (int64_t t = 0; t < L; ++t) {
          run += starts[t * K + k];
          S v = run;
          g[t * K + k] = v > 0 ? v : S(0);  // rounding can leave a marginal a hair below zero
          if (!std::isfinite(v)) g[t * K + k] = v;
          run -= ends[t * K + k];
        }
      }
    }
    for (int64_t i = 0; i < L * K && !bad; ++i)
      if (!std::isfinite(g[i]) || !std::isfinite(ex[i])) bad = 1;
    for (int64_t i = 0; i < K * D && !bad; ++i)
      if (!std::isfinite(acc[i])) bad = 1;
  }
  return bad;
}

// Viterbi forward pass over the elapsed-time table (kernels.viterbi_step, T steps); writes the
// back-pointers prev_k, prev_e (B,T,K) and the final table delta (B,K,D).
template <typename S>
void viterbi(int64_t B, int64_t T, int64_t K, int64_t D, const S* log_init_surv, const S* log_trans, const S* log_exit,
             const S* log_cont, const S* log_emit, const int64_t* lengths, S* delta_out, int64_t* prev_k, int64_t* prev_e) {
  const S ninf = -std::numeric_limits<S>::infinity();
  std::vector<S> delta(K * D), nd(K * D), best(K);
  std::vector<int64_t> arg(K);
  std::memset(prev_k, 0, sizeof(int64_t) * B * T * K);
  std::memset(prev_e, 0, sizeof(int64_t) * B * T * K);
  for (int64_t b = 0; b < B; ++b) {
    const S* lt = log_trans + b * K * K;
    const S* lx = log_exit + b * K * D;
    const S* lco = log_cont + b * K * (D > 1 ? D - 1 : 1);
    const S* le = log_emit + b * T * K;
    for (int64_t i = 0; i < K * D; ++i) delta[i] = ninf;
    for (int64_t k = 0; k < K; ++k) delta[k * D] = log_init_surv[b * K + k] + le[k];
    for (int64_t t = 1; t < lengths[b]; ++t) {
      for (int64_t k = 0; k < K; ++k) {  // best elapsed time to leave each state
        S m = delta[k * D] + lx[k * D];
        int64_t am = 0;
        for (int64_t e = 1; e < D; ++e) {
          S v = delta[k * D + e] + lx[k * D + e];
          if (v > m) { m = v; am = e; }
        }
        best[k] = m;
        arg[k] = am;
      }
      for (int64_t j = 0; j < K; ++j) {
        S m = best[0] + lt[j];
        int64_t am = 0;
        for (int64_t k = 1; k < K; ++k) {
          S v = best[k] + lt[k * K + j];
          if (v > m) { m = v; am = k; }
        }
        S y = le[t * K + j];
        nd[j * D] = m + y;
        for (int64_t e = 1; e < D; ++e) nd[j * D + e] = delta[j * D + e - 1] + lco[j * (D - 1) + e - 1] + y;
        prev_k[(b * T + t) * K + j] = am;
        prev_e[(b * T + t) * K + j] = arg[am];
      }
      delta.swap(nd);
    }
    std::memcpy(delta_out + b * K * D, delta.data(), sizeof(S) * K * D);
  }
}

// One online filter step on a single (K, D) table in place (Filter.step): propagate (unless
// first), then the emission step. Writes probs (K); returns log p(y_t | y_<t).
template <typename S>
S filter_step(S* table, const S* init, const S* trans, const S* dur, const S* le, int64_t K, int64_t D, int first, S cap,
              S* probs) {
  std::vector<S> pred(K * D), mass(K), entry(K), factor(K);
  if (first)
    start_table(init, dur, static_cast<const int64_t*>(nullptr), K, D, pred.data(), mass.data());
  else
    propagate(table, trans, dur, K, D, pred.data(), entry.data(), mass.data());
  return emit(pred.data(), mass.data(), le, cap, K, D, table, probs, factor.data());
}

// H predicted steps from one filtered (K, W) table with constant per-state log-factors (K),
// by the exact recursion (kernels.predict_steps); dur (K, W) as prepared there. Writes out (H, K).
// Two savings, the marginals unchanged (the same products; only sums are taken in another order):
// the emission's per-state factor is applied while the next step shifts the table (one pass per
// step instead of two), and a residual time that cannot end inside the horizon is not carried
// column by column: after h steps only the columns c < H - h - 1 can still feed an exit, the rest
// of each row is one lump that only scales (its entries: the tail sums of dur), so a step costs
// about H - h columns instead of W.
template <typename S>
void predict(const S* table, const S* trans, const S* dur, const S* log_factor, int64_t K, int64_t W, int64_t H, S cap,
             S* out) {
  std::vector<S> cur(table, table + K * W), next(K * W), tail(K * (W + 1)), lump(K, S(0)), scale(K, S(1)), mass(K),
      entry(K), factor(K);
  for (int64_t k = 0; k < K; ++k) {  // tail[k, j] = Σ_{d ≥ j} dur[k, d]
    tail[k * (W + 1) + W] = 0;
    for (int64_t d = W - 1; d >= 0; --d) tail[k * (W + 1) + d] = tail[k * (W + 1) + d + 1] + dur[k * W + d];
  }
  int64_t w = W;  // columns of cur carried one by one; the rest of row k is lump[k]
  for (int64_t h = 0; h < H; ++h) {
    const int64_t w_next = std::max<int64_t>(0, std::min(W, H - h - 1));
    for (int64_t j = 0; j < K; ++j) entry[j] = 0;
    for (int64_t k = 0; k < K; ++k) {
      S e = cur[k * W] * scale[k];
      if (e != 0)
        for (int64_t j = 0; j < K; ++j) entry[j] += e * trans[k * K + j];
    }
    for (int64_t k = 0; k < K; ++k) {
      const S* a = cur.data() + k * W;
      const S* p = dur + k * W;
      S* o = next.data() + k * W;
      const S f = scale[k], en = entry[k];
      S m = 0;
      const int64_t shifted = std::min(w_next, w - 1);  // columns d with a[d + 1] carried
#pragma omp simd reduction(+ : m)
      for (int64_t d = 0; d < shifted; ++d) {
        o[d] = a[d + 1] * f + en * p[d];
        m += o[d];
      }
      for (int64_t d = shifted; d < w_next; ++d) {  // beyond the table's last column: only entries
        o[d] = en * p[d];
        m += o[d];
      }
      S rest = 0;  // carried columns that join the lump
      for (int64_t c = w_next + 1; c < w; ++c) rest += a[c];
      lump[k] = (rest + lump[k]) * f + en * tail[k * (W + 1) + w_next];
      mass[k] = m + lump[k];
    }
    scales(mass.data(), log_factor, cap, K, out + h * K, factor.data());
    for (int64_t k = 0; k < K; ++k) scale[k] = factor[k];
    std::swap(cur, next);
    w = w_next;
  }
}


// Finite-horizon LQT (lqt.LQTSolver, eq. 15-17): the one-step backward Riccati recursion in
// Cholesky form, fused (the torch reference is LQTSolver._solve_flat with block_size=1, same
// operations in the same order, so the two agree to rounding). Per plan b, with z = [x; 1] (n1 = n+1)
// and N = m + n1:
//   W_t = V_tᵀ V_t, V_t = Lᵀ [I_r 0 −x̂_t] for Q_t = L Lᵀ (the factor from qfactor, else computed
//   here; returns 1 when some Q_t is not positive definite and qfactor is null);
//   λ = eps4 · max_t,i Q_t[i,i] (1 · eps4 if that is 0); terminal factor chol(W_{T-1} + λI);
//   step s = T-1 … 0: E = Fᵀ L_z, G = D_s + E Eᵀ with D_s = step_R + λ step_shift (+ W_{s-1} in the
//   z block for s ≥ 1), L = chol(G), L_z = L[m:, m:]; gains K̃_s = L_uu⁻ᵀ L_zuᵀ (m, n1).
// Shapes: targets (B,T,n); Q, qfactor (B,T,r,r); Ft (N,n1); step_R, step_shift (N,N); gains
// (B,T,m,n1). Returns 2 when a step's Hessian was not positive definite (NaN gains follow), else 0.
// NN, MM, RR > 0 fix (n, m, r) at compile time (the loops unroll; same operations), 0: as passed.
template <typename S, int64_t NN, int64_t MM, int64_t RR>
int riccati_sized(int64_t B, int64_t T, int64_t n_, int64_t m_, int64_t r_, const S* targets, const S* Q,
                  const S* qfactor, const S* Ft, const S* step_R, const S* step_shift, S eps4, S* gains) {
  const int64_t n = NN ? NN : n_, m = MM ? MM : m_, r = RR ? RR : r_;
  const int64_t n1 = n + 1, N = m + n1;
  std::vector<S> Lq(r * r), V(r * n1), W(n1 * n1), Lz(n1 * n1), E(N * n1), G(N * N), C(N * N), rows(m * n1);
  int status = 0;
  // Cholesky in place of the lower triangle of an (k, k) matrix (upper triangle zeroed); false if not PD
  auto cholesky = [](S* a, int64_t k) {
    bool ok = true;
    for (int64_t j = 0; j < k; ++j) {
      S d = a[j * k + j];
      for (int64_t p = 0; p < j; ++p) d -= a[j * k + p] * a[j * k + p];
      if (!(d > 0)) ok = false;
      S ljj = std::sqrt(d);
      a[j * k + j] = ljj;
      for (int64_t i = j + 1; i < k; ++i) {
        S v = a[i * k + j];
        for (int64_t p = 0; p < j; ++p) v -= a[i * k + p] * a[j * k + p];
        a[i * k + j] = v / ljj;
      }
      for (int64_t i = 0; i < j; ++i) a[i * k + j] = 0;
    }
    return ok;
  };
  for (int64_t b = 0; b < B; ++b) {
    const S* x = targets + b * T * n;
    const S* q = Q + b * T * r * r;
    S lam = 0;
    for (int64_t t = 0; t < T; ++t)
      for (int64_t i = 0; i < r; ++i) lam = std::max(lam, q[t * r * r + i * r + i]);
    lam = (lam > 0 ? lam : S(1)) * eps4;
    // weight of x_t on z: W = Vᵀ V (n1, n1)
    auto weight = [&](int64_t t) -> bool {
      if (qfactor) {
        std::memcpy(Lq.data(), qfactor + (b * T + t) * r * r, sizeof(S) * r * r);
      } else {
        std::memcpy(Lq.data(), q + t * r * r, sizeof(S) * r * r);
        if (!cholesky(Lq.data(), r)) return false;
      }
      for (int64_t i = 0; i < r; ++i) {  // row i of V: Lᵀ[i, :] = L[:, i]
        S acc = 0;
        for (int64_t j = 0; j < r; ++j) {
          V[i * n1 + j] = Lq[j * r + i];
          acc += Lq[j * r + i] * x[t * n + j];
        }
        for (int64_t j = r; j < n; ++j) V[i * n1 + j] = 0;
        V[i * n1 + n] = -acc;
      }
      for (int64_t i = 0; i < n1; ++i)
        for (int64_t j = 0; j < n1; ++j) {
          S acc = 0;
          for (int64_t p = 0; p < r; ++p) acc += V[p * n1 + i] * V[p * n1 + j];
          W[i * n1 + j] = acc;
        }
      return true;
    };
    for (int64_t i = 0; i < N * N; ++i) C[i] = step_R[i] + lam * step_shift[i];
    if (!weight(T - 1)) return 1;
    for (int64_t i = 0; i < n1; ++i)
      for (int64_t j = 0; j < n1; ++j) Lz[i * n1 + j] = W[i * n1 + j] + (i == j ? lam : S(0));
    if (!cholesky(Lz.data(), n1)) status = 2;
    for (int64_t s = T - 1; s >= 0; --s) {
      std::memcpy(G.data(), C.data(), sizeof(S) * N * N);
      if (s >= 1) {
        if (!weight(s - 1)) return 1;
        for (int64_t i = 0; i < n1; ++i)
          for (int64_t j = 0; j < n1; ++j) G[(m + i) * N + m + j] = W[i * n1 + j] + G[(m + i) * N + m + j];
      }
      for (int64_t i = 0; i < N; ++i)  // E = Fᵀ L_z (L_z lower triangular)
        for (int64_t j = 0; j < n1; ++j) {
          S acc = 0;
          for (int64_t p = j; p < n1; ++p) acc += Ft[i * n1 + p] * Lz[p * n1 + j];
          E[i * n1 + j] = acc;
        }
      for (int64_t i = 0; i < N; ++i)  // G += E Eᵀ (lower triangle is all the factorisation reads)
        for (int64_t j = 0; j <= i; ++j) {
          S acc = 0;
          for (int64_t p = 0; p < n1; ++p) acc += E[i * n1 + p] * E[j * n1 + p];
          G[i * N + j] += acc;
        }
      if (!cholesky(G.data(), N)) status = 2;
      // K̃ = U⁻¹ L_zuᵀ with U = L_uuᵀ upper: back substitution row by row (lqt._solve_upper)
      S* out = gains + (b * T + s) * m * n1;
      for (int64_t i = m - 1; i >= 0; --i) {
        for (int64_t c = 0; c < n1; ++c) {
          S acc = G[(m + c) * N + i];
          for (int64_t j = i + 1; j < m; ++j) acc -= G[j * N + i] * out[j * n1 + c];
          out[i * n1 + c] = acc / G[i * N + i];
        }
      }
      for (int64_t i = 0; i < n1; ++i)
        for (int64_t j = 0; j < n1; ++j) Lz[i * n1 + j] = G[(m + i) * N + m + j];
    }
  }
  return status;
}

template <typename S>
int riccati(int64_t B, int64_t T, int64_t n, int64_t m, int64_t r, const S* targets, const S* Q, const S* qfactor,
            const S* Ft, const S* step_R, const S* step_shift, S eps4, S* gains) {
  // the double integrators of the library: 3-D and 2-D, position-only or full-state weights
  if (n == 6 && m == 3 && r == 3)
    return riccati_sized<S, 6, 3, 3>(B, T, n, m, r, targets, Q, qfactor, Ft, step_R, step_shift, eps4, gains);
  if (n == 6 && m == 3 && r == 6)
    return riccati_sized<S, 6, 3, 6>(B, T, n, m, r, targets, Q, qfactor, Ft, step_R, step_shift, eps4, gains);
  if (n == 4 && m == 2 && r == 2)
    return riccati_sized<S, 4, 2, 2>(B, T, n, m, r, targets, Q, qfactor, Ft, step_R, step_shift, eps4, gains);
  return riccati_sized<S, 0, 0, 0>(B, T, n, m, r, targets, Q, qfactor, Ft, step_R, step_shift, eps4, gains);
}

}  // namespace

#define TORCHHSMM_EXPORT(S, SUFFIX)                                                                                     \
  extern "C" void forward_##SUFFIX(int64_t B, int64_t T, int64_t K, int64_t D, const S* init, const S* trans,         \
                                   const S* dur, const S* log_emit, const int64_t* lengths, const int64_t* widths,     \
                                   double cap, S* alpha, S* alpha0, S* probs, S* entry, S* log_c, S* last) {           \
    FlushSubnormals guard;                                                                                             \
    forward<S>(B, T, K, D, init, trans, dur, log_emit, lengths, widths, S(cap), alpha, alpha0, probs, entry, log_c,    \
               last);                                                                                                  \
  }                                                                                                                    \
  extern "C" int backward_##SUFFIX(int64_t B, int64_t T, int64_t K, int64_t D, const S* alpha, const S* alpha0,       \
                                   const S* entry, const S* log_c, const S* log_emit, const S* init, const S* trans,   \
                                   const S* dur, const S* beta_end, const int64_t* lengths, const int64_t* widths,     \
                                   double cap, S* gamma, S* exit_next, S* dur_acc) {                                   \
    FlushSubnormals guard;                                                                                             \
    return backward<S>(B, T, K, D, alpha, alpha0, entry, log_c, log_emit, init, trans, dur, beta_end, lengths, widths, \
                       S(cap), gamma, exit_next, dur_acc);                                                             \
  }                                                                                                                    \
  extern "C" void viterbi_##SUFFIX(int64_t B, int64_t T, int64_t K, int64_t D, const S* log_init_surv,                \
                                   const S* log_trans, const S* log_exit, const S* log_cont, const S* log_emit,        \
                                   const int64_t* lengths, S* delta, int64_t* prev_k, int64_t* prev_e) {               \
    FlushSubnormals guard;                                                                                             \
    viterbi<S>(B, T, K, D, log_init_surv, log_trans, log_exit, log_cont, log_emit, lengths, delta, prev_k, prev_e);   \
  }                                                                                                                    \
  extern "C" double filter_step_##SUFFIX(S* table, const S* init, const S* trans, const S* dur, const S* le,           \
                                         int64_t K, int64_t D, int first, double cap, S* probs) {                      \
    FlushSubnormals guard;                                                                                             \
    return double(filter_step<S>(table, init, trans, dur, le, K, D, first, S(cap), probs));                           \
  }                                                                                                                    \
  extern "C" void predict_##SUFFIX(const S* table, const S* trans, const S* dur, const S* log_factor, int64_t K,      \
                                   int64_t W, int64_t H, double cap, S* out) {                                         \
    FlushSubnormals guard;                                                                                             \
    predict<S>(table, trans, dur, log_factor, K, W, H, S(cap), out);                                                   \
  }                                                                                                                    \
  extern "C" int riccati_##SUFFIX(int64_t B, int64_t T, int64_t n, int64_t m, int64_t r, const S* targets,            \
                                  const S* Q, const S* qfactor, const S* Ft, const S* step_R, const S* step_shift,    \
                                  double eps4, S* gains) {                                                             \
    FlushSubnormals guard;                                                                                             \
    return riccati<S>(B, T, n, m, r, targets, Q, qfactor, Ft, step_R, step_shift, S(eps4), gains);                     \
  }

TORCHHSMM_EXPORT(double, f64)
TORCHHSMM_EXPORT(float, f32)
