// CPU forward of spmt_rl.moments._kernel.ExpPairContract, fused and tiled (float64).
//
// For each unit (pair k, batch element b), with p = [P, alpha], r = [R, gamma] (N x C, C = D + 1):
//     Q[i, j] = exp(p[i] . r[j]) = exp2(y[i, j]),   y = log2(e) (alpha_i + gamma_j + P_i . R_j)
//     out1 = beta_a^T Q beta_b,   out2 = <W, Q> (diagonal pairs with W only)
// and, when gradients are needed, the backward's products, stored transposed (2 f x N, rows C .. f - 1 of
// each half zero):
//     uv  = [[beta_b R, beta_b]^T Q^T ; [beta_a P, beta_a]^T Q]
//     uvw = [[R, 1]^T (Q * W)^T       ; [P, 1]^T (Q * W)]
// Q is formed in MI x NJ tiles that stay in L1 while every product they contribute to is accumulated (row
// sums as lane partials, column sums in place), so no N x N matrix is written to memory. A diagonal pair
// promised symmetric (Q and W) forms only the tiles of the upper triangle and lets each stand for its
// transpose too. exp2 is exp2_fast (about 1 ulp) where every |y| of a row is provably at most 1000, or
// checked (and the scalar std::exp2 for rows out of its range: subnormal results, overflow, NaN).
// Units are independent and each is computed whole by one thread in a fixed order, so the results are
// bitwise the same for any number of threads.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <memory>
#include <tuple>
#include <vector>

#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace {

#if defined(__AVX512F__)
constexpr int L = 8;  // doubles per vector
#else
constexpr int L = 4;
#endif
typedef double vd __attribute__((vector_size(8 * L)));
typedef int64_t vi __attribute__((vector_size(8 * L)));

constexpr int MI = 8;        // rows per tile
constexpr int NJ = 16 * L;   // columns per tile
constexpr int MAX_C = 16;    // largest supported D + 1
constexpr double LOG2E = 1.4426950408889634;

inline vd splat(double x) {
#if defined(__AVX512F__)
  return _mm512_set1_pd(x);
#elif defined(__AVX__)
  return _mm256_set1_pd(x);
#else
  return x + -vd{};  // x + (-0) == x for every x, so this folds to a broadcast
#endif
}

inline vd load(const double* p) {
  vd v;
  std::memcpy(&v, p, sizeof v);
  return v;
}

inline void store(double* p, vd v) { std::memcpy(p, &v, sizeof v); }

// The first `count` (< L) doubles at p, the other lanes zero.
inline vd load_partial(const double* p, int count) {
  vd v = vd{};
  std::memcpy(&v, p, sizeof(double) * count);
  return v;
}

// Lane sum in a fixed order (pairwise: halves, quarters, ...).
inline double hsum(vd v) {
  double a[L];
  std::memcpy(a, &v, sizeof v);
  for (int w = L / 2; w >= 1; w /= 2)
    for (int l = 0; l < w; ++l) a[l] += a[l + w];
  return a[0];
}

inline int64_t hmax(vi v) {
  int64_t m = v[0];
  for (int l = 1; l < L; ++l) m = std::max(m, v[l]);
  return m;
}

// Bits of |y|, ordered as integers: finite < inf < NaN.
inline vi abs_bits(vd y) { return (vi)y & INT64_MAX; }

// Rows whose bound on |y| is at most this skip the range check of the exponents (margin for rounding).
constexpr double FAST_BOUND = 1000.0;

// Largest |y| that exp2_fast handles; its result is a normal number there.
const int64_t MAX_FAST_BITS = [] {
  double m = 1020.0;
  int64_t b;
  std::memcpy(&b, &m, sizeof b);
  return b;
}();

// 2^(j / 16), j = 0 .. 15, rounded to double.
alignas(64) constexpr double EXP2_TABLE[16] = {
    0x1.0000000000000p+0, 0x1.0b5586cf9890fp+0, 0x1.172b83c7d517bp+0, 0x1.2387a6e756238p+0,
    0x1.306fe0a31b715p+0, 0x1.3dea64c123422p+0, 0x1.4bfdad5362a27p+0, 0x1.5ab07dd485429p+0,
    0x1.6a09e667f3bcdp+0, 0x1.7a11473eb0187p+0, 0x1.8ace5422aa0dbp+0, 0x1.9c49182a3f090p+0,
    0x1.ae89f995ad3adp+0, 0x1.c199bdd85529cp+0, 0x1.d5818dcfba487p+0, 0x1.ea4afa2a490dap+0};

// EXP2_TABLE[idx & 15] per lane.
inline vd exp2_table(vi idx) {
#if defined(__AVX512F__)
  return _mm512_permutex2var_pd(_mm512_load_pd(EXP2_TABLE), (__m512i)idx, _mm512_load_pd(EXP2_TABLE + 8));
#else
  vd t;
  for (int l = 0; l < L; ++l) t[l] = EXP2_TABLE[idx[l] & 15];
  return t;
#endif
}

// 2^y for |y| <= 1020 (the result is a normal number there): y = n + j / 16 + x with m = 16 n + j =
// round(16 y) and |x| <= 1/32 (exact), 2^x - 1 = x q(x) with q a degree-5 near-minimax polynomial (relative
// error 1.5e-17), 2^y = 2^n (T_j + T_j x q(x)), 2^n added to the exponent field. Error about 1 ulp.
inline vd exp2_fast(vd y) {
  const vd shift = splat(0x1.8p48);  // ulp 1/16: y + shift holds m in its low mantissa bits
  const vd t = y + shift;
  const vd x = y - (t - shift);
  vd q = splat(0x1.430a1d08ec681p-13);
  q = q * x + 0x1.5d897e525c216p-10;
  q = q * x + 0x1.3b2ab6fb41213p-7;
  q = q * x + 0x1.c6b08d6f2a289p-5;
  q = q * x + 0x1.ebfbdff82c590p-3;
  q = q * x + 0x1.62e42fefa39f3p-1;
  const vi bits = (vi)t;
  const vd tj = exp2_table(bits);
  const vd r = tj * (x * q) + tj;
  return (vd)((vi)r + ((bits << 48) & int64_t(0xfff0000000000000ULL)));
}

// Per-thread work space of one unit, for N support points (np: N rounded up to a multiple of L).
// Transposed (C x np, zero beyond N) and row (N x C) forms of the product factors, with
// xr = [beta_b R, beta_b], xl = [beta_a P, beta_a], r1 = [R, 1], p1 = [P, 1].
struct Scratch {
  int n = 0, np = 0, c = 0;
  std::unique_ptr<double, decltype(&std::free)> mem{nullptr, &std::free};
  double *r1t, *xrt, *xlt, *p1t;  // C x np; the exponent uses the first D rows of r1t
  double *gs;                     // np: log2(e) gamma
  double *v, *vw, *uc, *ucw;      // C x np: column sums of Q and Q * W with xl, p1 (and mirrored: xr, r1)
  double *ps, *xl, *p1, *xr, *r1; // N x C; ps = log2(e) [P, alpha]
  double* bound;                  // N: a bound on |y| over row i (see prepare)
  double *ul, *uwl, *vl, *vwl;    // MI x C x L: lane partials of row sums (mirrored: vl, vwl)
  double *qt, *qw;                // MI x NJ: the tile of Q and of Q * W

  void resize(int n_, int c_) {
    if (n_ == n && c_ == c) return;
    n = n_, c = c_, np = (n + L - 1) / L * L;
    const size_t cn = size_t(c) * np, nc = size_t(n) * c, lanes = size_t(MI) * c * L, tile = size_t(MI) * NJ;
    double** ptrs[] = {&r1t, &xrt, &xlt, &p1t, &gs, &v, &vw, &uc, &ucw, &ps, &xl, &p1, &xr, &r1, &bound,
                       &ul, &uwl, &vl, &vwl, &qt, &qw};
    const size_t sizes[] = {cn, cn, cn, cn, size_t(np), cn, cn, cn, cn, nc, nc, nc, nc, nc, size_t(n),
                            lanes, lanes, lanes, lanes, tile, tile};
    size_t total = 0;
    for (size_t sz : sizes) total += (sz + L - 1) / L * L;
    mem.reset(static_cast<double*>(std::aligned_alloc(64, total * sizeof(double))));
    TORCH_CHECK(mem, "exp_pair_forward: out of memory");
    double* at = mem.get();
    for (size_t k = 0; k < sizeof(sizes) / sizeof(sizes[0]); ++k) {
      *ptrs[k] = at;
      at += (sizes[k] + L - 1) / L * L;
    }
  }
};

// One unit's inputs and outputs.
struct Unit {
  const double *p, *r, *ba, *bb, *w;  // w: N x N, or null
  double *out1, *out2, *uv, *uvw;     // out2, uv, uvw: null when not computed
  bool sym;                           // Q (and W) symmetric: only the upper triangle of tiles is formed
};

// Fills the work space from the unit's inputs (O(N C)).
template <int C>
void prepare(const Unit& u, Scratch& s) {
  constexpr int D = C - 1;
  const int n = s.n, np = s.np;
  for (double* t : {s.r1t, s.xrt, s.xlt, s.p1t})  // the columns beyond N (the others are set below)
    for (int k = 0; k < C; ++k) std::memset(t + k * np + n, 0, sizeof(double) * (np - n));
  std::memset(s.gs + n, 0, sizeof(double) * (np - n));
  if (u.uv) {  // the column-sum accumulators in use
    std::memset(s.v, 0, sizeof(double) * C * np);
    if (u.w) std::memset(s.vw, 0, sizeof(double) * C * np);
    if (u.sym) std::memset(s.uc, 0, sizeof(double) * C * np);
    if (u.sym && u.w) std::memset(s.ucw, 0, sizeof(double) * C * np);
  }
  for (int i = 0; i < n; ++i) {
    const double *pi = u.p + i * C, *ri = u.r + i * C;
    for (int k = 0; k < C; ++k) {
      const double pk = k < D ? pi[k] : 1.0, rk = k < D ? ri[k] : 1.0;
      s.r1t[k * np + i] = s.r1[i * C + k] = rk;
      s.p1t[k * np + i] = s.p1[i * C + k] = pk;
      s.xrt[k * np + i] = s.xr[i * C + k] = u.bb[i] * rk;
      s.xlt[k * np + i] = s.xl[i * C + k] = u.ba[i] * pk;
      s.ps[i * C + k] = LOG2E * pi[k];
    }
    s.gs[i] = LOG2E * ri[D];
  }
  // |y_ij| <= |log2e alpha_i| + max |log2e gamma| + sum_k |log2e P_ik| max |R_k| (NaN if any input is)
  auto amax = [](double a, double x) { return std::isnan(x) || std::fabs(x) > a ? std::fabs(x) : a; };
  std::array<double, C> rmax{};
  for (int j = 0; j < n; ++j) {
    rmax[D] = amax(rmax[D], s.gs[j]);
    for (int k = 0; k < D; ++k) rmax[k] = amax(rmax[k], s.r1t[k * np + j]);
  }
  for (int i = 0; i < n; ++i) {
    double b = std::fabs(s.ps[i * C + D]) + rmax[D];
    for (int k = 0; k < D; ++k) b += std::fabs(s.ps[i * C + k]) * rmax[k];
    s.bound[i] = b;
  }
}

// Exponents y of RB rows (their broadcast log2(e) [P_i, alpha_i] in pb[r]) at nv vectors of columns from j0,
// into q[r]: the loads of [R, gamma] are shared between the rows, and two partial sums per row halve the
// dependency chain.
template <int C, int RB>
inline void exponents(const Scratch& s, const std::array<std::array<vd, C>, RB>& pb, int j0, int nv,
                      const std::array<double*, RB>& q) {
  const double* __restrict rt = s.r1t;
  const double* __restrict gs = s.gs;
  const int np = s.np;
  for (int v = 0; v < nv; ++v) {
    const int j = j0 + v * L;
    const vd g = load(gs + j);
    std::array<vd, RB> y0, y1;
    for (int r = 0; r < RB; ++r) y0[r] = pb[r][C - 1] + g, y1[r] = vd{};
    for (int k = 0; k + 1 < C - 1; k += 2) {
      const vd x0 = load(rt + k * np + j), x1 = load(rt + (k + 1) * np + j);
      for (int r = 0; r < RB; ++r) y0[r] = pb[r][k] * x0 + y0[r], y1[r] = pb[r][k + 1] * x1 + y1[r];
    }
    if ((C - 1) % 2) {
      const vd x0 = load(rt + (C - 2) * np + j);
      for (int r = 0; r < RB; ++r) y0[r] = pb[r][C - 2] * x0 + y0[r];
    }
    for (int r = 0; r < RB; ++r) store(q[r] + v * L, y0[r] + y1[r]);
  }
}

// 2^y in place for nv vectors at q. `checked`: some |y| may exceed the fast range (or be NaN), so the row
// is scanned first and, if so, goes through the scalar exp2.
inline void exp2_row(double* __restrict q, int nv, bool checked) {
  if (checked) {
    vi mx = vi{};
    for (int v = 0; v < nv; ++v) {
      const vi a = abs_bits(load(q + v * L));
      mx = a > mx ? a : mx;
    }
    if (hmax(mx) > MAX_FAST_BITS) {
      for (int j = 0; j < nv * L; ++j) q[j] = std::exp2(q[j]);
      return;
    }
  }
  for (int v = 0; v < nv; ++v) store(q + v * L, exp2_fast(load(q + v * L)));
}

// Q (and Q * W) of the tile rows i0 .. i0 + mi - 1, columns j0 .. j0 + nv L - 1, into s.qt (s.qw);
// columns at or beyond N come out zero. The exponents go through the tile first, then exp2 in place: short
// dependency chains rather than one long one per vector.
template <int C>
void form_tile(const Unit& u, const Scratch& s, int i0, int mi, int j0, int nv) {
  const int n = s.n, tail = std::min(L, n - (j0 + (nv - 1) * L));  // valid lanes of the last vector
  auto broadcast = [&](int i) {
    std::array<vd, C> pb;
    for (int k = 0; k < C; ++k) pb[k] = splat(s.ps[i * C + k]);
    return pb;
  };
  int ii = 0;
  for (; ii + 1 < mi; ii += 2)
    exponents<C, 2>(s, {broadcast(i0 + ii), broadcast(i0 + ii + 1)}, j0, nv, {s.qt + ii * NJ, s.qt + (ii + 1) * NJ});
  if (ii < mi) exponents<C, 1>(s, {broadcast(i0 + ii)}, j0, nv, {s.qt + ii * NJ});
  vi tail_mask;
  for (int l = 0; l < L; ++l) tail_mask[l] = l < tail ? -1 : 0;
  for (ii = 0; ii < mi; ++ii) {
    double* __restrict q = s.qt + ii * NJ;
    exp2_row(q, nv, !(s.bound[i0 + ii] <= FAST_BOUND));
    store(q + (nv - 1) * L, (vd)((vi)load(q + (nv - 1) * L) & tail_mask));
    if (!u.w) continue;
    const double* w = u.w + size_t(i0 + ii) * n + j0;
    double* __restrict qw = s.qw + ii * NJ;
    for (int v = 0; v < nv - 1; ++v) store(qw + v * L, load(q + v * L) * load(w + v * L));
    const int last = (nv - 1) * L;
    store(qw + last, load(q + last) * load_partial(w + last, tail));
  }
}

// Lane partials of row products: acc[ii][c] += sum_j tile[ii, j] x[c, j] over the tile's columns.
template <int R>
void row_products(const double* tile, int mi, const double* x, int np, int j0, int nv, double* acc) {
  int ii = 0;
  for (; ii + 1 < mi; ii += 2) {
    std::array<vd, R> a0{}, a1{};
    const double *t0 = tile + ii * NJ, *t1 = t0 + NJ;
    for (int v = 0; v < nv; ++v) {
      const vd q0 = load(t0 + v * L), q1 = load(t1 + v * L);
      for (int c = 0; c < R; ++c) {
        const vd xc = load(x + c * np + j0 + v * L);
        a0[c] = q0 * xc + a0[c];
        a1[c] = q1 * xc + a1[c];
      }
    }
    for (int c = 0; c < R; ++c) {
      double *s0 = acc + (ii * R + c) * L, *s1 = s0 + R * L;
      store(s0, load(s0) + a0[c]);
      store(s1, load(s1) + a1[c]);
    }
  }
  for (; ii < mi; ++ii) {
    std::array<vd, R> a0{};
    const double* t0 = tile + ii * NJ;
    for (int v = 0; v < nv; ++v) {
      const vd q0 = load(t0 + v * L);
      for (int c = 0; c < R; ++c) a0[c] = q0 * load(x + c * np + j0 + v * L) + a0[c];
    }
    for (int c = 0; c < R; ++c) {
      double* s0 = acc + (ii * R + c) * L;
      store(s0, load(s0) + a0[c]);
    }
  }
}

// Column products: out[c, j] += sum_i x[i0 + ii, c] tile[ii, j] over the tile's rows, two vectors of
// columns at a time (independent accumulator chains).
template <int C>
void col_products(const double* tile, int i0, int mi, const double* x, int np, int j0, int nv, double* out) {
  int v = 0;
  for (; v + 1 < nv; v += 2) {
    const int j = j0 + v * L;
    std::array<vd, C> a, b;
    for (int c = 0; c < C; ++c) a[c] = load(out + c * np + j), b[c] = load(out + c * np + j + L);
    for (int ii = 0; ii < mi; ++ii) {
      const vd q0 = load(tile + ii * NJ + v * L), q1 = load(tile + ii * NJ + v * L + L);
      const double* xi = x + (i0 + ii) * C;
      for (int c = 0; c < C; ++c) {
        const vd xc = splat(xi[c]);
        a[c] = xc * q0 + a[c];
        b[c] = xc * q1 + b[c];
      }
    }
    for (int c = 0; c < C; ++c) store(out + c * np + j, a[c]), store(out + c * np + j + L, b[c]);
  }
  for (; v < nv; ++v) {
    const int j = j0 + v * L;
    std::array<vd, C> a;
    for (int c = 0; c < C; ++c) a[c] = load(out + c * np + j);
    for (int ii = 0; ii < mi; ++ii) {
      const vd q = load(tile + ii * NJ + v * L);
      const double* xi = x + (i0 + ii) * C;
      for (int c = 0; c < C; ++c) a[c] = splat(xi[c]) * q + a[c];
    }
    for (int c = 0; c < C; ++c) store(out + c * np + j, a[c]);
  }
}

// The products of the tile's vectors v0 .. v0 + nv - 1 (columns from j0 = the tile's first column + v0 L).
// Always: row sums into ul (uwl), and with Grad column sums into v (vw). Mirror (a tile of the strict upper
// triangle of a symmetric Q, standing for its transpose too): also the transposed contributions, row sums
// into vl (vwl) and column sums into uc (ucw). Without Grad, R = 1: only the beta rows (and W's ones).
template <int C, bool Grad, bool Mirror>
void tile_products(const Unit& u, const Scratch& s, int i0, int mi, int v0, int j0, int nv) {
  constexpr int R = Grad ? C : 1;
  const int np = s.np, off = v0 * L;
  const double *qt = s.qt + off, *qw = s.qw + off;
  const int last = C - R;  // first row of the transposed factors used: all (Grad) or the last one
  row_products<R>(qt, mi, s.xrt + last * np, np, j0, nv, s.ul);
  if (Mirror) row_products<R>(qt, mi, s.xlt + last * np, np, j0, nv, s.vl);
  if (u.w) {
    row_products<R>(qw, mi, s.r1t + last * np, np, j0, nv, s.uwl);
    if (Mirror && Grad) row_products<R>(qw, mi, s.p1t, np, j0, nv, s.vwl);
    if (Mirror && !Grad) row_products<R>(qw, mi, s.r1t + last * np, np, j0, nv, s.vwl);  // ones, as uwl
  }
  if (!Grad) return;
  col_products<C>(qt, i0, mi, s.xl, np, j0, nv, s.v);
  if (Mirror) col_products<C>(qt, i0, mi, s.xr, np, j0, nv, s.uc);
  if (u.w) {
    col_products<C>(qw, i0, mi, s.p1, np, j0, nv, s.vw);
    if (Mirror) col_products<C>(qw, i0, mi, s.r1, np, j0, nv, s.ucw);
  }
}

// The row block's totals: with Grad the row products U (uv, uvw rows 0 .. C - 1; a symmetric unit adds the
// mirrored column sums of the earlier blocks) and the mirrored part of V; without, out1 and out2.
template <int C, bool Grad>
void finish_rows(const Unit& u, Scratch& s, int i0, int mi) {
  constexpr int R = Grad ? C : 1;
  const int n = s.n, np = s.np;
  for (int ii = 0; ii < mi; ++ii) {
    const int i = i0 + ii;
    const double *ur = s.ul + ii * R * L, *vr = s.vl + ii * R * L;
    const double *wr = s.uwl + ii * R * L, *vwr = s.vwl + ii * R * L;
    if (!Grad) {
      *u.out1 += u.ba[i] * hsum(load(ur)) + (u.sym ? u.bb[i] * hsum(load(vr)) : 0.0);
      if (u.w) *u.out2 += hsum(load(wr)) + (u.sym ? hsum(load(vwr)) : 0.0);
      continue;
    }
    for (int c = 0; c < C; ++c) {
      u.uv[c * n + i] = hsum(load(ur + c * L)) + (u.sym ? s.uc[c * np + i] : 0.0);
      if (u.sym) s.v[c * np + i] += hsum(load(vr + c * L));
      if (!u.w) continue;
      u.uvw[c * n + i] = hsum(load(wr + c * L)) + (u.sym ? s.ucw[c * np + i] : 0.0);
      if (u.sym) s.vw[c * np + i] += hsum(load(vwr + c * L));
    }
  }
}

// Row block i0 .. i0 + mi - 1 of one unit: forms its tiles (for a symmetric unit only the columns from
// i0 on, the MI x MI diagonal block in full and the rest mirrored) and accumulates their products.
template <int C, bool Grad>
void row_block(const Unit& u, Scratch& s, int i0, int mi) {
  constexpr int R = Grad ? C : 1;
  const int np = s.np;
  for (double* t : {s.ul, s.uwl, s.vl, s.vwl}) std::memset(t, 0, sizeof(double) * MI * R * L);
  const int start = u.sym ? i0 : 0;
  for (int j0 = start; j0 < np; j0 += NJ) {
    const int nv = std::min(NJ, np - j0) / L;
    form_tile<C>(u, s, i0, mi, j0, nv);
    if (!u.sym) {
      tile_products<C, Grad, false>(u, s, i0, mi, 0, j0, nv);
      continue;
    }
    const int nd = j0 == i0 ? std::min(nv, MI / L) : 0;  // vectors of the diagonal block
    if (nd) tile_products<C, Grad, false>(u, s, i0, mi, 0, j0, nd);
    if (nv > nd) tile_products<C, Grad, true>(u, s, i0, mi, nd, j0 + nd * L, nv - nd);
  }
  finish_rows<C, Grad>(u, s, i0, mi);
}

// Rows [0, C) of each half of a (2 f x N) product block: the first half is in place already, the second is
// copied from `upper` (C x np); the padding rows are zeroed.
void finish_block(double* out, const double* upper, int c, int f, int n, int np) {
  std::memset(out + size_t(c) * n, 0, sizeof(double) * (f - c) * n);
  for (int k = 0; k < c; ++k) std::memcpy(out + size_t(f + k) * n, upper + size_t(k) * np, sizeof(double) * n);
  std::memset(out + size_t(f + c) * n, 0, sizeof(double) * (f - c) * n);
}

template <int C>
void run_unit(const Unit& u, Scratch& s, int n, int f) {
  s.resize(n, C);
  prepare<C>(u, s);
  *u.out1 = 0.0;
  if (u.w) *u.out2 = 0.0;
  for (int i0 = 0; i0 < n; i0 += MI) {
    const int mi = std::min(MI, n - i0);
    if (u.uv)
      row_block<C, true>(u, s, i0, mi);
    else
      row_block<C, false>(u, s, i0, mi);
  }
  if (!u.uv) return;
  // out1 = beta_a . (Q beta_b), out2 = 1 . ((Q * W) 1): the products' rows C - 1
  for (int i = 0; i < n; ++i) *u.out1 += u.ba[i] * u.uv[(C - 1) * n + i];
  finish_block(u.uv, s.v, C, f, n, s.np);
  if (!u.uvw) return;
  for (int i = 0; i < n; ++i) *u.out2 += u.uvw[(C - 1) * n + i];
  finish_block(u.uvw, s.vw, C, f, n, s.np);
}

using UnitFn = void (*)(const Unit&, Scratch&, int, int);

template <int... Cs>
UnitFn pick(int c, std::integer_sequence<int, Cs...>) {
  UnitFn fns[] = {&run_unit<Cs + 1>...};
  return fns[c - 1];
}

// (out1 (K, B), out2 (E, B), uv (K, B, 2 f, N) or empty, uvw (E, B, 2 f, N) or empty); see the file's head.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> exp_pair_forward(
    const at::Tensor& p, const at::Tensor& r, const at::Tensor& beta_a, const at::Tensor& beta_b,
    const std::optional<at::Tensor>& inv_kernel, int64_t e, bool need_grad, bool symmetric_diagonal, int64_t f) {
  TORCH_CHECK(p.dim() == 4 && r.sizes() == p.sizes(), "exp_pair_forward: p, r must be (K, B, N, D + 1)");
  TORCH_CHECK(p.scalar_type() == at::kDouble && r.scalar_type() == at::kDouble, "exp_pair_forward: float64 only");
  TORCH_CHECK(p.device().is_cpu() && r.device().is_cpu(), "exp_pair_forward: CPU tensors only");
  const int64_t k_pairs = p.size(0), bsz = p.size(1), n = p.size(2), c = p.size(3);
  TORCH_CHECK(c >= 1 && c <= MAX_C, "exp_pair_forward: D + 1 must be in [1, ", MAX_C, "]");
  TORCH_CHECK(f >= c && e >= 0 && e <= k_pairs, "exp_pair_forward: bad f or e");
  TORCH_CHECK(n < (int64_t(1) << 30), "exp_pair_forward: N too large");
  const bool has_w = inv_kernel.has_value() && inv_kernel->defined();
  const auto pc = p.contiguous(), rc = r.contiguous();
  const auto ba = beta_a.contiguous(), bb = beta_b.contiguous();
  TORCH_CHECK(ba.scalar_type() == at::kDouble && bb.scalar_type() == at::kDouble && ba.device().is_cpu() &&
                  bb.device().is_cpu() && ba.sizes() == at::IntArrayRef({k_pairs, n}) && bb.sizes() == ba.sizes(),
              "exp_pair_forward: beta_a, beta_b must be float64 (K, N) on the CPU");
  at::Tensor w;
  if (has_w) {
    w = inv_kernel->contiguous();
    TORCH_CHECK(w.scalar_type() == at::kDouble && w.device().is_cpu() && w.sizes() == at::IntArrayRef({e, n, n}),
                "exp_pair_forward: inv_kernel must be float64 (E, N, N) on the CPU");
  }
  const auto opts = p.options();
  auto out1 = at::zeros({k_pairs, bsz}, opts), out2 = at::zeros({e, bsz}, opts);
  auto uv = need_grad ? at::empty({k_pairs, bsz, 2 * f, n}, opts) : at::empty({0}, opts);
  auto uvw = need_grad && has_w ? at::empty({e, bsz, 2 * f, n}, opts) : at::empty({0}, opts);
  const int64_t units = k_pairs * bsz;
  if (units == 0 || n == 0) return {out1, out2, uv.zero_(), uvw.zero_()};
  const UnitFn fn = pick(int(c), std::make_integer_sequence<int, MAX_C>{});
  const double *pp = pc.data_ptr<double>(), *rp = rc.data_ptr<double>();
  const double *bap = ba.data_ptr<double>(), *bbp = bb.data_ptr<double>();
  const double* wp = has_w ? w.data_ptr<double>() : nullptr;
  double *o1 = out1.data_ptr<double>(), *o2 = out2.data_ptr<double>();
  double* uvp = need_grad ? uv.data_ptr<double>() : nullptr;
  double* uvwp = need_grad && has_w ? uvw.data_ptr<double>() : nullptr;
  const int64_t block = 2 * f * n;
  auto unit = [&](int64_t idx) {
    const int64_t k = idx / bsz;  // pair; diagonal pairs (k < e): out2 and uvw share the index idx
    const bool diag = k < e, diag_w = has_w && diag;
    return Unit{pp + idx * n * c, rp + idx * n * c, bap + k * n, bbp + k * n, diag_w ? wp + k * n * n : nullptr,
                o1 + idx, diag_w ? o2 + idx : nullptr, uvp ? uvp + idx * block : nullptr,
                diag_w && uvwp ? uvwp + idx * block : nullptr, diag && symmetric_diagonal};
  };
  // Units are handed out one at a time in index order (the diagonal pairs, the costlier ones with W,
  // first); each is computed whole by one thread, so the results do not depend on the thread count.
  std::atomic<int64_t> next{0};
  at::parallel_for(0, at::get_num_threads(), 1, [&](int64_t t0, int64_t t1) {
    Scratch s;
    for (int64_t t = t0; t < t1; ++t)
      for (int64_t idx = next++; idx < units; idx = next++) fn(unit(idx), s, int(n), int(f));
  });
  return {out1, out2, uv, uvw};
}

// ---- The rows p, r of GP moment matching's output pairs, and their backward -------------------------------
// (spmt_rl.moments.gp._pair_rows in torch operations). For pair k = (a, b), batch element t and support point
// i, with nu_i = X_i - m_t, u_a = L_a^{-1} nu_i (L_a^{-1} = diag(inv_l2_a)), log k_a = log s_a^2 - nu_i . u_a / 2
// and the symmetric G = g[k, t]:
//     p_i = [G u_a, log k_a - logdet[k, t] / 2 + u_a . G u_a / 2],   r_i = [u_b, log k_b + u_b . G u_b / 2].
// Every unit (k, t) is O(N D^2) work and is computed whole by one thread (L support points per vector, in a fixed
// order): bitwise the same for any thread count.

struct RowArgs {
  const double *x, *m, *il2, *lsv, *g;
  const int64_t *ia, *ib;
  int64_t bsz, n, d;
};

// Every tensor float64 on the CPU (the rows' callers pass contiguous copies).
void check_f64(std::initializer_list<const at::Tensor*> tensors, const char* name) {
  for (const at::Tensor* t : tensors)
    TORCH_CHECK(t->scalar_type() == at::kDouble && t->device().is_cpu(), name, ": float64 CPU tensors only");
}

void check_rows_args(const at::Tensor& x, const at::Tensor& m, const at::Tensor& il2, const at::Tensor& g,
                     const at::Tensor& ia, const at::Tensor& ib, const char* name) {
  check_f64({&x, &m, &il2, &g}, name);
  TORCH_CHECK(ia.scalar_type() == at::kLong && ib.scalar_type() == at::kLong && ia.is_contiguous() &&
                  ib.is_contiguous() && ia.dim() == 1 && ib.sizes() == ia.sizes(),
              name, ": pair_a, pair_b must be contiguous int64 (K,)");
  TORCH_CHECK(x.dim() == 2 && m.dim() == 2 && m.size(1) == x.size(1) && il2.dim() == 2 && il2.size(1) == x.size(1),
              name, ": support (N, D), mean (B, D), inv_l2 (E, D)");
  const int64_t d = x.size(1), k = ia.size(0);
  TORCH_CHECK(d >= 1 && d < MAX_C, name, ": D must be in [1, ", MAX_C - 1, "]");
  TORCH_CHECK(g.dim() == 4 && g.size(0) == k && g.size(1) == m.size(0) && g.size(2) == d && g.size(3) == d, name,
              ": g must be (K, B, D, D)");
  const int64_t e = il2.size(0), *pa = ia.data_ptr<int64_t>(), *pb = ib.data_ptr<int64_t>();
  for (int64_t j = 0; j < k; ++j)
    TORCH_CHECK(pa[j] >= 0 && pa[j] < e && pb[j] >= 0 && pb[j] < e, name, ": pair index out of range");
}

// f(std::integral_constant<int, d>{}) for d in [1, MAX_C - 1]: the row kernels are compiled for each input
// dimension, so that their per-point vectors (D of them, and D x D accumulators) are fixed-size arrays the
// compiler keeps in registers and fully unrolled loops.
template <class F, int... Ds>
void with_dim_impl(int d, F&& f, std::integer_sequence<int, Ds...>) {
  ((d == Ds + 1 ? (f(std::integral_constant<int, Ds + 1>{}), true) : false) || ...);
}

template <class F>
void with_dim(int64_t d, F&& f) {
  with_dim_impl(int(d), f, std::make_integer_sequence<int, MAX_C - 1>{});
}

// out[c] = sum_j G[c, j] v[j] for the D x D matrix G (row-major), vectors of L support points.
template <int D>
inline void mat_vec(const double* G, const vd* v, vd* out) {
  for (int c = 0; c < D; ++c) {
    vd acc = vd{};
    for (int j = 0; j < D; ++j) acc += splat(G[c * D + j]) * v[j];
    out[c] = acc;
  }
}

// The support points (N, D) transposed, D x np with N rounded up to a multiple of L and zeros beyond N, so
// that one vector holds one dimension of L consecutive points.
struct SupportT {
  int64_t np;
  std::vector<double> xt;
  SupportT(const double* x, int64_t n, int64_t d) : np((n + L - 1) / L * L), xt(d * np, 0.0) {
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < d; ++j) xt[j * np + i] = x[i * d + j];
  }
  // X_i[j] - m[j] for the L points from i0.
  vd diff(int j, int64_t i0, const double* m) const { return load(xt.data() + j * np + i0) - splat(m[j]); }
};

// The L doubles at p, or for the last, partial vector of a row its `lanes` doubles and zeros.
inline vd load_lanes(const double* p, int lanes) { return lanes == L ? load(p) : load_partial(p, lanes); }

// (p, r), each (K, B, N, D + 1), from support (N, D), mean (B, D), inv_l2 (E, D), log_sv (E,), g (K, B, D, D),
// logdet (K, B) and the pairs' outputs pair_a, pair_b (K,).
std::tuple<at::Tensor, at::Tensor> pair_rows(const at::Tensor& support, const at::Tensor& mean, const at::Tensor& inv_l2,
                                             const at::Tensor& log_sv, const at::Tensor& g, const at::Tensor& logdet,
                                             const at::Tensor& pair_a, const at::Tensor& pair_b) {
  const auto x = support.contiguous(), m = mean.contiguous(), il2 = inv_l2.contiguous(), gc = g.contiguous();
  const auto lsv = log_sv.contiguous(), ld = logdet.contiguous(), ia = pair_a.contiguous(), ib = pair_b.contiguous();
  check_rows_args(x, m, il2, gc, ia, ib, "pair_rows");
  const int64_t k_pairs = ia.size(0), bsz = m.size(0), n = x.size(0), d = x.size(1), c = d + 1;
  check_f64({&lsv, &ld}, "pair_rows");
  TORCH_CHECK(lsv.dim() == 1 && lsv.size(0) == il2.size(0) && ld.sizes() == at::IntArrayRef({k_pairs, bsz}),
              "pair_rows: log_sv must be (E,), logdet (K, B)");
  auto p = at::empty({k_pairs, bsz, n, c}, x.options()), r = at::empty({k_pairs, bsz, n, c}, x.options());
  const double *xp = x.data_ptr<double>(), *mp = m.data_ptr<double>(), *lp = il2.data_ptr<double>();
  const double *sp = lsv.data_ptr<double>(), *gp = gc.data_ptr<double>(), *ldp = ld.data_ptr<double>();
  const int64_t *pa = ia.data_ptr<int64_t>(), *pb = ib.data_ptr<int64_t>();
  double *po = p.data_ptr<double>(), *ro = r.data_ptr<double>();
  const SupportT xt(xp, n, d);
  with_dim(d, [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    at::parallel_for(0, k_pairs * bsz, 1, [&](int64_t u0, int64_t u1) {
      for (int64_t unit = u0; unit < u1; ++unit) {
        const int64_t k = unit / bsz, t = unit % bsz, a = pa[k], b = pb[k];
        const double *G = gp + unit * D * D, *la = lp + a * D, *lb = lp + b * D, *mt = mp + t * D;
        const vd half_ld = splat(0.5 * ldp[unit]), sa = splat(sp[a]), sb = splat(sp[b]), half = splat(0.5);
        vd ua[D], ub[D], uag[D], ubg[D];
        for (int64_t i0 = 0; i0 < n; i0 += L) {  // L support points per vector lane group
          vd qa = vd{}, qb = vd{};
          for (int j = 0; j < D; ++j) {
            const vd nu = xt.diff(j, i0, mt);
            ua[j] = nu * splat(la[j]), ub[j] = nu * splat(lb[j]);
            qa += nu * ua[j], qb += nu * ub[j];
          }
          mat_vec<D>(G, ua, uag);
          mat_vec<D>(G, ub, ubg);
          vd ga = vd{}, gb = vd{};
          for (int j = 0; j < D; ++j) ga += uag[j] * ua[j], gb += ubg[j] * ub[j];
          const vd alpha = (sa - half * qa) + half * ga - half_ld, gamma = (sb - half * qb) + half * gb;
          const int lanes = int(std::min<int64_t>(L, n - i0));
          for (int l = 0; l < lanes; ++l) {
            double *pi = po + (unit * n + i0 + l) * (D + 1), *ri = ro + (unit * n + i0 + l) * (D + 1);
            for (int j = 0; j < D; ++j) pi[j] = uag[j][l], ri[j] = ub[j][l];
            pi[D] = alpha[l], ri[D] = gamma[l];
          }
        }
      }
    });
  });
  return {p, r};
}

// The backward of pair_rows composed with exp_pair_forward's backward, for the gradients g1 (K, B) of out1 and
// g2 (E, B) of out2 (optional): (sum over i of d/dnu_i (K, B, D), d/dg (K, B, D, D), d/dlogdet (K, B)). uv, uvw
// are exp_pair_forward's products; p is pair_rows' output, checked for its shape (its G u_a is recomputed: a
// vector of points per product is cheaper than gathering it from p's rows).
std::tuple<at::Tensor, at::Tensor, at::Tensor> pair_rows_backward(
    const at::Tensor& support, const at::Tensor& mean, const at::Tensor& inv_l2, const at::Tensor& g,
    const at::Tensor& p, const at::Tensor& g1, const std::optional<at::Tensor>& g2, const at::Tensor& beta_a,
    const at::Tensor& beta_b, const at::Tensor& uv, const std::optional<at::Tensor>& uvw, const at::Tensor& pair_a,
    const at::Tensor& pair_b, int64_t e, int64_t f) {
  const auto x = support.contiguous(), m = mean.contiguous(), il2 = inv_l2.contiguous(), gc = g.contiguous();
  const auto ia = pair_a.contiguous(), ib = pair_b.contiguous();
  check_rows_args(x, m, il2, gc, ia, ib, "pair_rows_backward");
  const int64_t k_pairs = ia.size(0), bsz = m.size(0), n = x.size(0), d = x.size(1), c = d + 1;
  const bool has_w = g2.has_value() && g2->defined();
  const auto pc = p.contiguous(), g1c = g1.contiguous(), ba = beta_a.contiguous(), bb = beta_b.contiguous();
  const auto uvc = uv.contiguous();
  TORCH_CHECK(f >= c && e >= 0 && e <= k_pairs, "pair_rows_backward: bad f or e");
  TORCH_CHECK(pc.sizes() == at::IntArrayRef({k_pairs, bsz, n, c}) && g1c.sizes() == at::IntArrayRef({k_pairs, bsz}) &&
                  ba.sizes() == at::IntArrayRef({k_pairs, n}) && bb.sizes() == ba.sizes() &&
                  uvc.sizes() == at::IntArrayRef({k_pairs, bsz, 2 * f, n}),
              "pair_rows_backward: shapes of p, g1, beta_a, beta_b or uv do not match");
  at::Tensor g2c, uvwc;
  if (has_w) {
    TORCH_CHECK(uvw.has_value() && uvw->defined(), "pair_rows_backward: g2 needs uvw");
    g2c = g2->contiguous(), uvwc = uvw->contiguous();
    TORCH_CHECK(g2c.sizes() == at::IntArrayRef({e, bsz}) && uvwc.sizes() == at::IntArrayRef({e, bsz, 2 * f, n}),
                "pair_rows_backward: shapes of g2 or uvw do not match");
  }
  check_f64({&pc, &g1c, &ba, &bb, &uvc}, "pair_rows_backward");
  if (has_w) check_f64({&g2c, &uvwc}, "pair_rows_backward");
  const auto opts = x.options();
  auto gnu = at::empty({k_pairs, bsz, d}, opts), gg = at::empty({k_pairs, bsz, d, d}, opts);
  auto gld = at::empty({k_pairs, bsz}, opts);
  const double *xp = x.data_ptr<double>(), *mp = m.data_ptr<double>(), *lp = il2.data_ptr<double>();
  const double *gp = gc.data_ptr<double>(), *g1p = g1c.data_ptr<double>();
  const double *bap = ba.data_ptr<double>(), *bbp = bb.data_ptr<double>(), *uvp = uvc.data_ptr<double>();
  const double *g2p = has_w ? g2c.data_ptr<double>() : nullptr, *uvwp = has_w ? uvwc.data_ptr<double>() : nullptr;
  const int64_t *pa = ia.data_ptr<int64_t>(), *pb = ib.data_ptr<int64_t>();
  double *gnup = gnu.data_ptr<double>(), *ggp = gg.data_ptr<double>(), *gldp = gld.data_ptr<double>();
  const SupportT xt(xp, n, d);
  with_dim(d, [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    at::parallel_for(0, k_pairs * bsz, 1, [&](int64_t u0, int64_t u1) {
      for (int64_t unit = u0; unit < u1; ++unit) {
        const int64_t k = unit / bsz, t = unit % bsz, a = pa[k], b = pb[k];
        const double *G = gp + unit * D * D, *la = lp + a * D, *lb = lp + b * D, *mt = mp + t * D;
        const vd s1 = splat(g1p[unit]);
        const double *bai = bap + k * n, *bbi = bbp + k * n;
        const double *left = uvp + unit * 2 * f * n, *right = left + f * n;  // rows c of [P, alpha], [R, gamma]
        const bool w = has_w && k < e;
        const vd s2 = splat(w ? g2p[unit] : 0.0), half = splat(0.5);
        const double *lw = w ? uvwp + unit * 2 * f * n : nullptr, *rw = w ? lw + f * n : nullptr;
        vd acc_g[D * D] = {}, acc_nu[D] = {}, acc_ld = vd{};
        vd ua[D], ub[D], uag[D], ubg[D], gp_[D + 1], gr[D + 1], guag[D], gua[D];
        for (int64_t i0 = 0; i0 < n; i0 += L) {
          // the tail's missing points load as zero weights, so they add exact zeros
          const int lanes = int(std::min<int64_t>(L, n - i0));
          auto ld = [&](const double* q) { return load_lanes(q + i0, lanes); };
          const vd wa = s1 * ld(bai), wb = s1 * ld(bbi);
          for (int j = 0; j <= D; ++j) {
            gp_[j] = wa * ld(left + j * n) + (w ? s2 * ld(lw + j * n) : vd{});
            gr[j] = wb * ld(right + j * n) + (w ? s2 * ld(rw + j * n) : vd{});
          }
          const vd g_alpha = gp_[D], g_gamma = gr[D];
          for (int j = 0; j < D; ++j) {
            const vd nu = xt.diff(j, i0, mt);
            ua[j] = nu * splat(la[j]), ub[j] = nu * splat(lb[j]);
            guag[j] = gp_[j] + half * g_alpha * ua[j];
          }
          mat_vec<D>(G, ua, uag);  // G u_a, p's first D columns
          mat_vec<D>(G, ub, ubg);
          mat_vec<D>(G, guag, gua);
          for (int j = 0; j < D; ++j) {
            gua[j] += half * g_alpha * uag[j];
            const vd gub = gr[j] + g_gamma * ubg[j];
            acc_nu[j] += gua[j] * splat(la[j]) - g_alpha * ua[j] + gub * splat(lb[j]) - g_gamma * ub[j];
            for (int l = 0; l < D; ++l) acc_g[j * D + l] += ua[j] * guag[l] + half * g_gamma * ub[j] * ub[l];
          }
          acc_ld -= half * g_alpha;
        }
        for (int j = 0; j < D; ++j) gnup[unit * D + j] = hsum(acc_nu[j]);
        for (int j = 0; j < D * D; ++j) ggp[unit * D * D + j] = hsum(acc_g[j]);
        gldp[unit] = hsum(acc_ld);
      }
    });
  });
  return {gnu, gg, gld};
}

// ---- The mean terms of GP moment matching, and their backward (spmt_rl.moments.gp._mean_parts) -------------
// Per batch element t and output a, with nut_i = L_a^{-1/2} (X_i - m_t) (L_a^{-1/2} = diag(inv_l_a)) and the
// lower Cholesky factor C of B_a = I + L_a^{-1/2} S L_a^{-1/2}:
//     bq_i = beta_ai exp(log s_a^2 - log|C| - |C^{-1} nut_i|^2 / 2),  mu = sum_i bq_i,  t = sum_i bq_i nut_i.

void check_mean_args(const at::Tensor& x, const at::Tensor& m, const at::Tensor& il, const at::Tensor& mat,
                     const char* name) {
  check_f64({&x, &m, &il, &mat}, name);
  TORCH_CHECK(x.dim() == 2 && m.dim() == 2 && m.size(1) == x.size(1) && il.dim() == 2 && il.size(1) == x.size(1),
              name, ": support (N, D), mean (B, D), inv_l (E, D)");
  const int64_t d = x.size(1);
  TORCH_CHECK(d >= 1 && d < MAX_C, name, ": D must be in [1, ", MAX_C - 1, "]");
  TORCH_CHECK(mat.dim() == 4 && mat.size(0) == m.size(0) && mat.size(1) == il.size(0) && mat.size(2) == d &&
                  mat.size(3) == d,
              name, ": the matrices must be (B, E, D, D)");
}

// (mu (B, E), t (B, E, D), bq (B, E, N)) from support (N, D), mean (B, D), inv_l (E, D), log_sv (E,),
// beta (E, N) and chol (B, E, D, D), lower.
std::tuple<at::Tensor, at::Tensor, at::Tensor> mean_rows(const at::Tensor& support, const at::Tensor& mean,
                                                         const at::Tensor& inv_l, const at::Tensor& log_sv,
                                                         const at::Tensor& beta, const at::Tensor& chol) {
  const auto x = support.contiguous(), m = mean.contiguous(), il = inv_l.contiguous(), lc = chol.contiguous();
  const auto lsv = log_sv.contiguous(), bt = beta.contiguous();
  check_mean_args(x, m, il, lc, "mean_rows");
  const int64_t bsz = m.size(0), e = il.size(0), n = x.size(0), d = x.size(1);
  check_f64({&lsv, &bt}, "mean_rows");
  TORCH_CHECK(lsv.sizes() == at::IntArrayRef({e}) && bt.sizes() == at::IntArrayRef({e, n}),
              "mean_rows: log_sv must be (E,), beta (E, N)");
  const auto opts = x.options();
  auto mu = at::empty({bsz, e}, opts), t = at::empty({bsz, e, d}, opts), bq = at::empty({bsz, e, n}, opts);
  const double *xp = x.data_ptr<double>(), *mp = m.data_ptr<double>(), *lp = il.data_ptr<double>();
  const double *sp = lsv.data_ptr<double>(), *btp = bt.data_ptr<double>(), *cp = lc.data_ptr<double>();
  double *mup = mu.data_ptr<double>(), *tp = t.data_ptr<double>(), *bqp = bq.data_ptr<double>();
  const SupportT xt(xp, n, d);
  with_dim(d, [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    at::parallel_for(0, bsz * e, 1, [&](int64_t u0, int64_t u1) {
      for (int64_t unit = u0; unit < u1; ++unit) {
        const int64_t tb = unit / e, a = unit % e;
        const double *C = cp + unit * D * D, *la = lp + a * D, *mt = mp + tb * D, *ba = btp + a * n;
        double log_det = 0.0;
        for (int j = 0; j < D; ++j) log_det += std::log(C[j * D + j]);
        const double base = sp[a] - log_det;
        vd nut[D], w[D], acc_t[D] = {}, acc_mu = vd{};
        for (int64_t i0 = 0; i0 < n; i0 += L) {  // L support points per vector; the tail's weights are zero
          const int lanes = int(std::min<int64_t>(L, n - i0));
          vd sq = vd{};
          for (int j = 0; j < D; ++j) {  // forward substitution: w = C^{-1} nut
            nut[j] = (xt.diff(j, i0, mt)) * splat(la[j]);
            vd v = nut[j];
            for (int l = 0; l < j; ++l) v -= splat(C[j * D + l]) * w[l];
            w[j] = v / splat(C[j * D + j]);
            sq += w[j] * w[j];
          }
          double bl[L] = {};
          for (int l = 0; l < lanes; ++l) bl[l] = ba[i0 + l] * std::exp(base - 0.5 * sq[l]);
          const vd bv = load(bl);
          std::memcpy(bqp + unit * n + i0, bl, sizeof(double) * lanes);
          acc_mu += bv;
          for (int j = 0; j < D; ++j) acc_t[j] += bv * nut[j];
        }
        mup[unit] = hsum(acc_mu);
        for (int j = 0; j < D; ++j) tp[unit * D + j] = hsum(acc_t[j]);
      }
    });
  });
  return {mu, t, bq};
}

// The N-sums of mean_rows' backward, for the gradients g_t (B, E, D) of t and g_mu (B, E) of mu, with
// ci = B_a^{-1} (B, E, D, D) and mean_rows' bq: with g_logq_i = bq_i (nut_i . g_t + g_mu),
// (sum_i (bq_i g_t - g_logq_i ci nut_i) * inv_l_a (B, E, D), sum_i g_logq_i nut_i nut_i^T (B, E, D, D),
// sum_i g_logq_i (B, E)).
std::tuple<at::Tensor, at::Tensor, at::Tensor> mean_rows_backward(
    const at::Tensor& support, const at::Tensor& mean, const at::Tensor& inv_l, const at::Tensor& ci,
    const at::Tensor& bq, const at::Tensor& g_t, const at::Tensor& g_mu) {
  const auto x = support.contiguous(), m = mean.contiguous(), il = inv_l.contiguous(), cic = ci.contiguous();
  const auto bqc = bq.contiguous(), gtc = g_t.contiguous(), gmc = g_mu.contiguous();
  check_mean_args(x, m, il, cic, "mean_rows_backward");
  const int64_t bsz = m.size(0), e = il.size(0), n = x.size(0), d = x.size(1);
  check_f64({&bqc, &gtc, &gmc}, "mean_rows_backward");
  TORCH_CHECK(bqc.sizes() == at::IntArrayRef({bsz, e, n}) && gtc.sizes() == at::IntArrayRef({bsz, e, d}) &&
                  gmc.sizes() == at::IntArrayRef({bsz, e}),
              "mean_rows_backward: bq (B, E, N), g_t (B, E, D), g_mu (B, E)");
  const auto opts = x.options();
  auto gnu = at::empty({bsz, e, d}, opts), gnn = at::empty({bsz, e, d, d}, opts), gsum = at::empty({bsz, e}, opts);
  const double *xp = x.data_ptr<double>(), *mp = m.data_ptr<double>(), *lp = il.data_ptr<double>();
  const double *cip = cic.data_ptr<double>(), *bqp = bqc.data_ptr<double>(), *gtp = gtc.data_ptr<double>();
  const double* gmp = gmc.data_ptr<double>();
  double *gnup = gnu.data_ptr<double>(), *gnnp = gnn.data_ptr<double>(), *gsp = gsum.data_ptr<double>();
  const SupportT xt(xp, n, d);
  with_dim(d, [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    at::parallel_for(0, bsz * e, 1, [&](int64_t u0, int64_t u1) {
      for (int64_t unit = u0; unit < u1; ++unit) {
        const int64_t tb = unit / e, a = unit % e;
        const double *Ci = cip + unit * D * D, *la = lp + a * D, *mt = mp + tb * D, *gt = gtp + unit * D;
        const vd gm = splat(gmp[unit]);
        vd nut[D], v[D], acc_nn[D * D] = {}, acc_nu[D] = {}, acc_s = vd{}, bq_sum = vd{};
        for (int64_t i0 = 0; i0 < n; i0 += L) {  // the tail's missing points have bq = 0: exact zeros
          const int lanes = int(std::min<int64_t>(L, n - i0));
          vd dot = vd{};
          for (int j = 0; j < D; ++j) {
            nut[j] = (xt.diff(j, i0, mt)) * splat(la[j]);
            dot += nut[j] * splat(gt[j]);
          }
          const double* bp = bqp + unit * n + i0;
          const vd b = load_lanes(bp, lanes), gl = (dot + gm) * b;
          mat_vec<D>(Ci, nut, v);
          bq_sum += b;
          acc_s += gl;
          for (int j = 0; j < D; ++j) {
            acc_nu[j] -= gl * v[j];
            for (int l = 0; l < D; ++l) acc_nn[j * D + l] += gl * nut[j] * nut[l];
          }
        }
        const double bs = hsum(bq_sum);
        for (int j = 0; j < D; ++j) gnup[unit * D + j] = (hsum(acc_nu[j]) + bs * gt[j]) * la[j];
        for (int j = 0; j < D * D; ++j) gnnp[unit * D * D + j] = hsum(acc_nn[j]);
        gsp[unit] = hsum(acc_s);
      }
    });
  });
  return {gnu, gnn, gsum};
}

}  // namespace

// Schemas, then the CPU kernels: registered for the CPU dispatch key (not as composite kernels), so that
// Python can give the operators shape-only ("fake") implementations for tracing (torch.compile).
TORCH_LIBRARY(spmt_rl_exp_pair, m) {
  m.def("forward(Tensor p, Tensor r, Tensor beta_a, Tensor beta_b, Tensor? inv_kernel, int e, bool need_grad, "
        "bool symmetric_diagonal, int f) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("pair_rows(Tensor support, Tensor mean, Tensor inv_l2, Tensor log_sv, Tensor g, Tensor logdet, "
        "Tensor pair_a, Tensor pair_b) -> (Tensor, Tensor)");
  m.def("pair_rows_backward(Tensor support, Tensor mean, Tensor inv_l2, Tensor g, Tensor p, Tensor g1, Tensor? g2, "
        "Tensor beta_a, Tensor beta_b, Tensor uv, Tensor? uvw, Tensor pair_a, Tensor pair_b, int e, int f) "
        "-> (Tensor, Tensor, Tensor)");
  m.def("mean_rows(Tensor support, Tensor mean, Tensor inv_l, Tensor log_sv, Tensor beta, Tensor chol) "
        "-> (Tensor, Tensor, Tensor)");
  m.def("mean_rows_backward(Tensor support, Tensor mean, Tensor inv_l, Tensor ci, Tensor bq, Tensor g_t, "
        "Tensor g_mu) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(spmt_rl_exp_pair, CPU, m) {
  m.impl("forward", &exp_pair_forward);
  m.impl("pair_rows", &pair_rows);
  m.impl("pair_rows_backward", &pair_rows_backward);
  m.impl("mean_rows", &mean_rows);
  m.impl("mean_rows_backward", &mean_rows_backward);
}
