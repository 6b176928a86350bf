// Fused CPU kernels of robodreamer.modules.mamba (Mamba-1 selective SSM), registered as the
// torch.ops.robodreamer_ssm namespace. Built on first use by mamba._build_native with
// torch.utils.cpp_extension.load; a float64 self-test against the Python references runs at
// load, and any failure falls back to the pure-PyTorch scan.
//
// Layout: (B, L, C) with unit stride on C; row (t) and batch strides may be arbitrary, so
// views of in_proj / x_proj outputs are read in place. Channels are processed in blocks of 16
// lanes (one AVX-512 float vector) with the (16 x d_state) SSM state block held in a small
// local buffer; exp / softplus / sigmoid are branch-free polynomial versions that the
// compiler vectorises.
//
// Bump _NATIVE_VERSION in mamba.py when an op's schema changes.

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/mm.h>
#include <ATen/ops/addmm.h>
#include <ATen/Parallel.h>
#include <torch/library.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <optional>
#include <vector>

#define RD_INLINE static inline __attribute__((always_inline))

namespace rdssm {

constexpr int64_t W = 16;   // vector width (floats in one AVX-512 register); padding unit
constexpr int64_t CH = 128; // channels per scan task: the N x CH state block stays in L1

inline int64_t round16(int64_t x) { return (x + W - 1) / W * W; }

// exp: Cephes expf polynomial, clamped to the normal range, ~2 ulp.
RD_INLINE float rd_exp(float x) {
  x = x > -87.0f ? x : -87.0f;
  x = x < 88.0f ? x : 88.0f;
  const float magic = 12582912.0f;  // 1.5 * 2^23: round to nearest integer
  float fx = (x * 1.44269504088896341f + magic) - magic;
  float r = x - fx * 0.693359375f;
  r = r - fx * (-2.12194440e-4f);
  float r2 = r * r;
  float p = 1.9875691500E-4f;
  p = p * r + 1.3981999507E-3f;
  p = p * r + 8.3334519073E-3f;
  p = p * r + 4.1665795894E-2f;
  p = p * r + 1.6666665459E-1f;
  p = p * r + 5.0000001201E-1f;
  p = p * r2 + r + 1.0f;
  int32_t k = (int32_t)fx;
  int32_t bits = (k + 127) << 23;
  return p * __builtin_bit_cast(float, bits);
}
RD_INLINE double rd_exp(double x) { return std::exp(x); }

// 1 / x for x in [1, 1e38] without a divide (a 512-bit divide measured ~10x slower than
// this on the KVM guests here): bit-trick guess + 3 Newton steps, rel. error < 3e-7.
RD_INLINE float rd_recip(float x) {
  x = x < 1e38f ? x : 1e38f;
  int32_t i = 0x7EF311C7 - __builtin_bit_cast(int32_t, x);
  float y = __builtin_bit_cast(float, i);
  y = y * (2.0f - x * y);
  y = y * (2.0f - x * y);
  y = y * (2.0f - x * y);
  return y;
}
RD_INLINE double rd_recip(double x) { return 1.0 / x; }

// log(1 + y) for y in [0, 1]: 2 atanh(s), s = y / (2 + y) in [0, 1/3].
RD_INLINE float rd_log1p_unit(float y) {
  float s = y * rd_recip(2.0f + y);
  float s2 = s * s;
  float p = 2.0f / 15.0f;
  p = p * s2 + 2.0f / 13.0f;
  p = p * s2 + 2.0f / 11.0f;
  p = p * s2 + 2.0f / 9.0f;
  p = p * s2 + 2.0f / 7.0f;
  p = p * s2 + 2.0f / 5.0f;
  p = p * s2 + 2.0f / 3.0f;
  p = p * s2 + 2.0f;
  return p * s;
}
RD_INLINE double rd_log1p_unit(double y) { return std::log1p(y); }

template <typename T> RD_INLINE T rd_softplus(T x) {
  T ax = x > T(0) ? x : -x;
  T m = x > T(0) ? x : T(0);
  return m + rd_log1p_unit(rd_exp(-ax));
}
template <typename T> RD_INLINE T rd_sigmoid(T x) { return rd_recip(T(1) + rd_exp(-x)); }

template <typename T> struct CView {  // read view [b, t, c], unit stride on c
  const T* p; int64_t sb, st;
  inline const T* row(int64_t b, int64_t t) const { return p + b * sb + t * st; }
};
template <typename T> struct MView {
  T* p; int64_t sb, st;
  inline T* row(int64_t b, int64_t t) const { return p + b * sb + t * st; }
};

// Parameters shared by the scan kernels, transposed / padded for channel-vector access,
// in one buffer: A = -exp(A_log) (N, Dp) | dt_proj weight^T (R, Dp) | dt bias (Dp) | D (Dp).
// Built per call (a few us for d_inner 256; nothing is cached between calls, so in-place
// weight updates of any kind, including through .data, are always seen).
inline int64_t packed_dp(int64_t D) { return round16(D) + CH; }

template <typename T>
void pack_into(T* buf, int64_t D, int64_t N, int64_t R, const T* Alog, const T* Wdt, const T* dbias, const T* Dv) {
  const int64_t Dp = packed_dp(D);
  std::fill(buf, buf + (N + R + 2) * Dp, T(0));
  T* At = buf;
  T* WdT = buf + N * Dp;
  T* bias = WdT + R * Dp;
  T* Dq = bias + Dp;
  for (int64_t d = 0; d < D; ++d) {
    for (int64_t n = 0; n < N; ++n) At[n * Dp + d] = Alog[d * N + n];
    for (int64_t r = 0; r < R; ++r) WdT[r * Dp + d] = Wdt[d * R + r];
    bias[d] = dbias ? dbias[d] : T(0);
    Dq[d] = Dv[d];
  }
  for (int64_t n = 0; n < N; ++n) {  // vectorised exp (scalar libm exp cost ~40 us per call here)
    T* __restrict a = At + n * Dp;
#pragma omp simd
    for (int64_t d = 0; d < D; ++d) a[d] = -rd_exp(a[d]);
  }
}

template <typename T> struct ScanParams {
  int64_t D, N, R, Dp;
  std::vector<T> store;
  const T *At, *WdT, *bias, *Dv;
  void set(const T* buf) { At = buf; WdT = buf + N * Dp; bias = WdT + R * Dp; Dv = bias + Dp; }
  ScanParams(int64_t D_, int64_t N_, int64_t R_, const T* Alog, const T* Wdt, const T* dbias, const T* Dv_)
      : D(D_), N(N_), R(R_), Dp(packed_dp(D_)), store((N_ + R_ + 2) * packed_dp(D_)) {
    pack_into(store.data(), D, N, R, Alog, Wdt, dbias, Dv_);
    set(store.data());
  }
  // pre[j] = bias + dt_low . Wdt[d0 + j, :]
  inline void delta_pre(const T* __restrict low, int64_t d0, int64_t wp, T* __restrict pre) const {
    const T* __restrict bp = bias + d0;
    for (int64_t j = 0; j < wp; ++j) pre[j] = bp[j];
    for (int64_t r = 0; r < R; ++r) {
      const T lr = low[r];
      const T* __restrict wr = WdT + r * Dp + d0;
#pragma omp simd
      for (int64_t j = 0; j < wp; ++j) pre[j] += lr * wr[j];
    }
  }
};

// ---------------------------------------------------------------- selective scan, shared steps
// The (N x wp) state block of channels d0 .. d0+w-1 of row b, read from h0 (B, D, N) and
// zero-padded to wp lanes; all zeros without h0.
template <typename T>
RD_INLINE void load_state_block(const T* h0, int64_t b, int64_t D, int64_t N, int64_t d0, int64_t w, int64_t wp,
                                T* __restrict h) {
  for (int64_t n = 0; n < N; ++n)
    for (int64_t j = 0; j < wp; ++j) h[n * wp + j] = (h0 && j < w) ? h0[(b * D + d0 + j) * N + n] : T(0);
}

// One time step of a channel block, before the state update: dt <- softplus(dt_pre),
// du = dt u (the input of the state update) and y = D u (the skip term the C h sum adds to).
template <typename T>
RD_INLINE void step_inputs(const T* __restrict uu, const T* __restrict Dq, int64_t wp, T* __restrict dt,
                           T* __restrict du, T* __restrict y) {
#pragma omp simd
  for (int64_t j = 0; j < wp; ++j) {
    T s = rd_softplus(dt[j]);
    dt[j] = s; du[j] = s * uu[j]; y[j] = Dq[j] * uu[j];
  }
}

// ---------------------------------------------------------------- selective scan, forward
// out[b,t,d] = (sum_n C[b,t,n] h[b,t,d,n] + D[d] u[b,t,d]) * silu(z[b,t,d]),
// h[t] = exp(dt A) h[t-1] + dt B[t] u[t], dt = softplus(dt_low[b,t,:] . Wdt[d,:] + bias[d]).
// One task = (batch row, chunk of up to CH channels); inner loops run over channels.
template <typename T>
void scan_fwd_kernel(int64_t Bsz, int64_t L, const ScanParams<T>& P, CView<T> u, CView<T> low,
                     CView<T> Bm, CView<T> Cm, CView<T> z, const T* h0, T* out, T* hlast) {
  const int64_t D = P.D, N = P.N, Dp = P.Dp;
  const int64_t nch = (D + CH - 1) / CH;
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(1, L * N * std::min(D, CH) / 16));
  at::parallel_for(0, Bsz * nch, grain, [&](int64_t beg, int64_t end) {
    std::vector<T> hbuf(N * CH), vb(5 * CH);
    T* __restrict h = hbuf.data();
    T* __restrict uu = vb.data();
    T* __restrict dt = uu + CH;
    T* __restrict du = dt + CH;
    T* __restrict y = du + CH;
    T* __restrict zz = y + CH;
    for (int64_t task = beg; task < end; ++task) {
      const int64_t b = task / nch, d0 = (task % nch) * CH, w = std::min(CH, D - d0), wp = round16(w);
      load_state_block(h0, b, D, N, d0, w, wp, h);
      const T* __restrict Dq = P.Dv + d0;
      for (int64_t t = 0; t < L; ++t) {
        const T* up = u.row(b, t) + d0;
        const T* zp = z.row(b, t) + d0;
        for (int64_t j = 0; j < w; ++j) { uu[j] = up[j]; zz[j] = zp[j]; }
        for (int64_t j = w; j < wp; ++j) { uu[j] = T(0); zz[j] = T(0); }
        P.delta_pre(low.row(b, t), d0, wp, dt);
        step_inputs(uu, Dq, wp, dt, du, y);
        const T* Bt = Bm.row(b, t);
        const T* Ct = Cm.row(b, t);
        for (int64_t n = 0; n < N; ++n) {
          const T bn = Bt[n], cn = Ct[n];
          const T* __restrict An = P.At + n * Dp + d0;
          T* __restrict hn = h + n * wp;
#pragma omp simd
          for (int64_t j = 0; j < wp; ++j) {
            T a = rd_exp(dt[j] * An[j]);
            T hv = a * hn[j] + du[j] * bn;
            hn[j] = hv;
            y[j] += hv * cn;
          }
        }
#pragma omp simd
        for (int64_t j = 0; j < wp; ++j) zz[j] = rd_sigmoid(zz[j]) * zz[j];
        T* o = out + (b * L + t) * D + d0;
#pragma omp simd
        for (int64_t j = 0; j < w; ++j) o[j] = y[j] * zz[j];
      }
      if (hlast)
        for (int64_t n = 0; n < N; ++n)
          for (int64_t j = 0; j < w; ++j) hlast[(b * D + d0 + j) * N + n] = h[n * wp + j];
    }
  });
}

// ---------------------------------------------------------------- selective scan, backward
// Per (batch row, channel chunk): recompute the forward scan into L x N x CH buffers
// (exp(dt A) and h; ~0.3 MB, L2-resident), then run the reverse (adjoint) scan with the
// adjoint state and dA accumulators in L1 and the gB / gC / g_dt_low dot products in
// registers. Parallel over batch rows; weight gradients use per-chunk accumulators.
template <typename T>
void scan_bwd_kernel(int64_t Bsz, int64_t L, const ScanParams<T>& P, CView<T> u, CView<T> low,
                     CView<T> Bm, CView<T> Cm, CView<T> z, const T* h0, const T* gout,
                     T* gu, MView<T> gz, MView<T> glow, MView<T> gB, MView<T> gC,
                     T* gAlog, T* gWdt, T* gbias, T* gDv) {
  const int64_t D = P.D, N = P.N, R = P.R, Dp = P.Dp;
  const int64_t nch = (D + CH - 1) / CH;
  const int64_t nchunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), Bsz));
  const int64_t accsz = (N + R + 2) * Dp;  // gA (N, Dp), gWdt^T (R, Dp), gbias, gD
  std::vector<T> acc(nchunks * accsz, T(0));
  at::parallel_for(0, nchunks, 1, [&](int64_t cb, int64_t ce) {
    std::vector<T> abuf(L * N * CH), hbuf(L * N * CH), tb(4 * L * CH), h0l(N * CH), gh(N * CH), vb(8 * CH);
    for (int64_t c = cb; c < ce; ++c) {
      T* gA_acc = acc.data() + c * accsz;
      T* gW_acc = gA_acc + N * Dp;
      T* gb_acc = gW_acc + R * Dp;
      T* gD_acc = gb_acc + Dp;
      const int64_t b_beg = Bsz * c / nchunks, b_end = Bsz * (c + 1) / nchunks;
      for (int64_t b = b_beg; b < b_end; ++b) {
        for (int64_t t = 0; t < L; ++t) {
          T* pb = gB.row(b, t); T* pc = gC.row(b, t); T* pl = glow.row(b, t);
          for (int64_t n = 0; n < N; ++n) { pb[n] = T(0); pc[n] = T(0); }
          for (int64_t r = 0; r < R; ++r) pl[r] = T(0);
        }
        for (int64_t ci = 0; ci < nch; ++ci) {
          const int64_t d0 = ci * CH, w = std::min(CH, D - d0), wp = round16(w);
          load_state_block(h0, b, D, N, d0, w, wp, h0l.data());
          const T* __restrict Dq = P.Dv + d0;
          T* ubuf = tb.data();         // u
          T* dtbuf = ubuf + L * wp;    // softplus(pre)
          T* sgbuf = dtbuf + L * wp;   // sigmoid(pre)
          T* ybuf = sgbuf + L * wp;    // pre-gate output (with D u)
          // forward recompute: the arithmetic of scan_fwd_kernel (step_inputs, then the same
          // state update), but it keeps sigmoid(dt_pre) (the softplus derivative), exp(dt A)
          // and every h_t of the chunk for the reverse sweep, where the forward keeps only the
          // running state: so the state-update loops stay two.
          for (int64_t t = 0; t < L; ++t) {
            T* __restrict uu = ubuf + t * wp;
            T* __restrict dt = dtbuf + t * wp;
            T* __restrict sg = sgbuf + t * wp;
            T* __restrict y = ybuf + t * wp;
            T* __restrict du = vb.data();
            const T* up = u.row(b, t) + d0;
            for (int64_t j = 0; j < w; ++j) uu[j] = up[j];
            for (int64_t j = w; j < wp; ++j) uu[j] = T(0);
            P.delta_pre(low.row(b, t), d0, wp, dt);
#pragma omp simd
            for (int64_t j = 0; j < wp; ++j) sg[j] = rd_sigmoid(dt[j]);
            step_inputs(uu, Dq, wp, dt, du, y);
            const T* Bt = Bm.row(b, t);
            const T* Ct = Cm.row(b, t);
            const T* __restrict hp = t > 0 ? hbuf.data() + (t - 1) * N * wp : h0l.data();
            T* __restrict hc = hbuf.data() + t * N * wp;
            T* __restrict ac = abuf.data() + t * N * wp;
            for (int64_t n = 0; n < N; ++n) {
              const T bn = Bt[n], cn = Ct[n];
              const T* __restrict An = P.At + n * Dp + d0;
              const int64_t o = n * wp;
#pragma omp simd
              for (int64_t j = 0; j < wp; ++j) {
                T a = rd_exp(dt[j] * An[j]);
                T hv = a * hp[o + j] + du[j] * bn;
                ac[o + j] = a; hc[o + j] = hv;
                y[j] += hv * cn;
              }
            }
          }
          // reverse scan
          for (int64_t i = 0; i < N * wp; ++i) gh[i] = T(0);
          T* __restrict gy = vb.data();
          T* __restrict gdt = gy + CH;
          T* __restrict guu = gdt + CH;
          T* __restrict du = guu + CH;
          T* __restrict go = du + CH;
          T* __restrict zz = go + CH;
          T* __restrict sgz = zz + CH;
          for (int64_t t = L - 1; t >= 0; --t) {
            const T* __restrict uu = ubuf + t * wp;
            const T* __restrict dt = dtbuf + t * wp;
            const T* __restrict sg = sgbuf + t * wp;
            const T* __restrict y = ybuf + t * wp;
            const T* gp = gout + (b * L + t) * D + d0;
            const T* zp = z.row(b, t) + d0;
            for (int64_t j = 0; j < w; ++j) { go[j] = gp[j]; zz[j] = zp[j]; }
            for (int64_t j = w; j < wp; ++j) { go[j] = T(0); zz[j] = T(0); }
#pragma omp simd
            for (int64_t j = 0; j < wp; ++j) sgz[j] = rd_sigmoid(zz[j]);
            T* __restrict gDa = gD_acc + d0;
#pragma omp simd
            for (int64_t j = 0; j < wp; ++j) {
              T s = sgz[j];
              T g = go[j] * zz[j] * s;
              gy[j] = g;
              sgz[j] = go[j] * y[j] * s * (T(1) + zz[j] * (T(1) - s));  // grad of z
              gDa[j] += g * uu[j];
              guu[j] = g * Dq[j];
              du[j] = dt[j] * uu[j];
              gdt[j] = T(0);
            }
            T* gzp = gz.row(b, t) + d0;
            for (int64_t j = 0; j < w; ++j) gzp[j] = sgz[j];
            const T* Bt = Bm.row(b, t);
            const T* Ct = Cm.row(b, t);
            T* gBt = gB.row(b, t);
            T* gCt = gC.row(b, t);
            const T* __restrict hp = t > 0 ? hbuf.data() + (t - 1) * N * wp : h0l.data();
            const T* __restrict hc = hbuf.data() + t * N * wp;
            const T* __restrict ac = abuf.data() + t * N * wp;
            for (int64_t n = 0; n < N; ++n) {
              const T bn = Bt[n], cn = Ct[n];
              const T* __restrict An = P.At + n * Dp + d0;
              T* __restrict gAn = gA_acc + n * Dp + d0;
              T* __restrict ghn = gh.data() + n * wp;
              const int64_t o = n * wp;
              T sc = T(0), sb = T(0);
#pragma omp simd reduction(+ : sc, sb)
              for (int64_t j = 0; j < wp; ++j) {
                T ght = ghn[j] + cn * gy[j];
                sc += gy[j] * hc[o + j];
                T a = ac[o + j];
                T ga = ght * hp[o + j] * a;
                gdt[j] += ga * An[j] + ght * uu[j] * bn;
                gAn[j] += ga * dt[j];
                guu[j] += ght * dt[j] * bn;
                sb += ght * du[j];
                ghn[j] = ght * a;
              }
              gCt[n] += sc;
              gBt[n] += sb;
            }
            // through softplus, then dt_proj (weight, bias, and its low-rank input)
            T* __restrict gba = gb_acc + d0;
#pragma omp simd
            for (int64_t j = 0; j < wp; ++j) {
              T g = gdt[j] * sg[j];
              gdt[j] = g;
              gba[j] += g;
            }
            const T* lowt = low.row(b, t);
            T* glt = glow.row(b, t);
            for (int64_t r = 0; r < R; ++r) {
              const T* __restrict wr = P.WdT + r * Dp + d0;
              T* __restrict gwr = gW_acc + r * Dp + d0;
              const T lr = lowt[r];
              T sl = T(0);
#pragma omp simd reduction(+ : sl)
              for (int64_t j = 0; j < wp; ++j) {
                sl += gdt[j] * wr[j];
                gwr[j] += gdt[j] * lr;
              }
              glt[r] += sl;
            }
            T* gup = gu + (b * L + t) * D + d0;
            for (int64_t j = 0; j < w; ++j) gup[j] = guu[j];
          }
        }
      }
    }
  });
  for (int64_t d = 0; d < D; ++d) {
    T sD = T(0), sb = T(0);
    for (int64_t c = 0; c < nchunks; ++c) {
      sb += acc[c * accsz + (N + R) * Dp + d];
      sD += acc[c * accsz + (N + R + 1) * Dp + d];
    }
    gDv[d] = sD;
    gbias[d] = sb;
    for (int64_t n = 0; n < N; ++n) {
      T s = T(0);
      for (int64_t c = 0; c < nchunks; ++c) s += acc[c * accsz + n * Dp + d];
      gAlog[d * N + n] = s * P.At[n * Dp + d];  // dA/dA_log = A
    }
    for (int64_t r = 0; r < R; ++r) {
      T s = T(0);
      for (int64_t c = 0; c < nchunks; ++c) s += acc[c * accsz + (N + r) * Dp + d];
      gWdt[d * R + r] = s;
    }
  }
}

// ---------------------------------------------------------------- causal depthwise conv + SiLU
// pre[b,t,d] = bias[d] + sum_k w[d,k] x[b, t-(K-1)+k, d]; x before t = 0 comes from
// `state` (B, D, K-1) when given, else 0. out = SiLU(pre) * mask[b,t].
template <typename T>
inline const T* conv_src(CView<T> x, const T* srow, int64_t b, int64_t idx, int64_t D, int64_t K1) {
  return idx >= 0 ? x.row(b, idx) : (srow ? srow + (K1 + idx) * D : nullptr);
}

// Row b of `state` (B, D, K-1) transposed into sbuf (K-1, D), the layout conv_src reads;
// nullptr without a state.
template <typename T>
inline const T* conv_state_rows(const T* state, int64_t b, int64_t D, int64_t K1, std::vector<T>& sbuf) {
  if (!state) return nullptr;
  for (int64_t d = 0; d < D; ++d)
    for (int64_t i = 0; i < K1; ++i) sbuf[i * D + d] = state[(b * D + d) * K1 + i];
  return sbuf.data();
}

// pre[d] for one (b, t), before SiLU and mask: the forward writes it, the backward recomputes
// it (instead of storing (B, L, D) pre-activations). wT is the weight transposed to (K, D).
template <typename T>
RD_INLINE void conv_pre(CView<T> x, const T* srow, const T* wT, const T* bias, int64_t b, int64_t t,
                        int64_t D, int64_t K, T* __restrict o) {
  const int64_t K1 = K - 1;
  for (int64_t d = 0; d < D; ++d) o[d] = bias[d];
  for (int64_t k = 0; k < K; ++k) {
    const T* __restrict src = conv_src(x, srow, b, t - K1 + k, D, K1);
    if (!src) continue;
    const T* __restrict wk = wT + k * D;
#pragma omp simd
    for (int64_t d = 0; d < D; ++d) o[d] += wk[d] * src[d];
  }
}

template <typename T>
void conv_fwd_kernel(int64_t Bsz, int64_t L, int64_t D, int64_t K, CView<T> x, const T* w,
                     const T* bias, const T* mask, const T* state, T* out, T* new_state) {
  const int64_t K1 = K - 1;
  std::vector<T> wT(K * D);
  for (int64_t d = 0; d < D; ++d)
    for (int64_t k = 0; k < K; ++k) wT[k * D + d] = w[d * K + k];
  const int64_t grain = std::max<int64_t>(1, 16384 / std::max<int64_t>(1, L * D));
  at::parallel_for(0, Bsz, grain, [&](int64_t beg, int64_t end) {
    std::vector<T> sbuf(state ? K1 * D : 0);
    for (int64_t b = beg; b < end; ++b) {
      const T* srow = conv_state_rows(state, b, D, K1, sbuf);
      for (int64_t t = 0; t < L; ++t) {
        T* __restrict o = out + (b * L + t) * D;
        conv_pre(x, srow, wT.data(), bias, b, t, D, K, o);
        const T m = mask ? mask[b * L + t] : T(1);
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) { T p = o[d]; o[d] = p * rd_sigmoid(p) * m; }
      }
      if (new_state) {
        for (int64_t i = 0; i < K1; ++i) {
          const T* src = conv_src(x, srow, b, L - K1 + i, D, K1);
          for (int64_t d = 0; d < D; ++d) new_state[(b * D + d) * K1 + i] = src ? src[d] : T(0);
        }
      }
    }
  });
}

template <typename T>
void conv_bwd_kernel(int64_t Bsz, int64_t L, int64_t D, int64_t K, CView<T> x, const T* w,
                     const T* bias, const T* mask, const T* state, const T* gout, MView<T> gx,
                     T* gw, T* gbias) {
  const int64_t K1 = K - 1;
  std::vector<T> wT(K * D);
  for (int64_t d = 0; d < D; ++d)
    for (int64_t k = 0; k < K; ++k) wT[k * D + d] = w[d * K + k];
  const int64_t nchunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), Bsz));
  const int64_t accsz = K * D + D;
  std::vector<T> acc(nchunks * accsz, T(0));
  at::parallel_for(0, nchunks, 1, [&](int64_t cb, int64_t ce) {
    std::vector<T> gp(L * D), sbuf(state ? K1 * D : 0);
    for (int64_t c = cb; c < ce; ++c) {
      T* gw_acc = acc.data() + c * accsz;
      T* gb_acc = gw_acc + K * D;
      const int64_t b_beg = Bsz * c / nchunks, b_end = Bsz * (c + 1) / nchunks;
      for (int64_t b = b_beg; b < b_end; ++b) {
        const T* srow = conv_state_rows(state, b, D, K1, sbuf);
        for (int64_t t = 0; t < L; ++t) {
          T* __restrict g = gp.data() + t * D;
          conv_pre(x, srow, wT.data(), bias, b, t, D, K, g);
          const T m = mask ? mask[b * L + t] : T(1);
          const T* __restrict go = gout + (b * L + t) * D;
#pragma omp simd
          for (int64_t d = 0; d < D; ++d) {
            T p = g[d];
            T s = rd_sigmoid(p);
            T gg = go[d] * m * s * (T(1) + p * (T(1) - s));
            g[d] = gg;
            gb_acc[d] += gg;
          }
          for (int64_t k = 0; k < K; ++k) {
            const T* __restrict src = conv_src(x, srow, b, t - K1 + k, D, K1);
            if (!src) continue;
            T* __restrict gwk = gw_acc + k * D;
#pragma omp simd
            for (int64_t d = 0; d < D; ++d) gwk[d] += g[d] * src[d];
          }
        }
        for (int64_t s = 0; s < L; ++s) {
          T* __restrict o = gx.row(b, s);
          for (int64_t d = 0; d < D; ++d) o[d] = T(0);
          for (int64_t k = 0; k < K; ++k) {
            const int64_t t = s + K1 - k;
            if (t >= L) continue;
            const T* __restrict wk = wT.data() + k * D;
            const T* __restrict g = gp.data() + t * D;
#pragma omp simd
            for (int64_t d = 0; d < D; ++d) o[d] += wk[d] * g[d];
          }
        }
      }
    }
  });
  for (int64_t d = 0; d < D; ++d) {
    T sb = T(0);
    for (int64_t c = 0; c < nchunks; ++c) sb += acc[c * accsz + K * D + d];
    gbias[d] = sb;
    for (int64_t k = 0; k < K; ++k) {
      T s = T(0);
      for (int64_t c = 0; c < nchunks; ++c) s += acc[c * accsz + k * D + d];
      gw[d * K + k] = s;
    }
  }
}

// ---------------------------------------------------------------- RMSNorm
// y = x * rstd * w, rstd = 1 / sqrt(mean(x^2) + eps), rows of a contiguous (M, D).
template <typename T>
void rms_fwd_kernel(int64_t M, int64_t D, const T* x, const T* w, T eps, T* y, T* rstd) {
  const int64_t grain = std::max<int64_t>(1, 32768 / std::max<int64_t>(1, D));
  at::parallel_for(0, M, grain, [&](int64_t beg, int64_t end) {
    for (int64_t i = beg; i < end; ++i) {
      const T* __restrict xi = x + i * D;
      T* __restrict yi = y + i * D;
      T ss = T(0);
#pragma omp simd reduction(+ : ss)
      for (int64_t d = 0; d < D; ++d) ss += xi[d] * xi[d];
      const T r = T(1) / std::sqrt(ss / T(D) + eps);
      if (rstd) rstd[i] = r;
#pragma omp simd
      for (int64_t d = 0; d < D; ++d) yi[d] = xi[d] * r * w[d];
    }
  });
}

template <typename T>
void rms_bwd_kernel(int64_t M, int64_t D, const T* x, const T* w, const T* rstd, const T* gy, T* gx, T* gw) {
  const int64_t nchunks = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), M));
  std::vector<T> acc(nchunks * D, T(0));
  at::parallel_for(0, nchunks, 1, [&](int64_t cb, int64_t ce) {
    for (int64_t c = cb; c < ce; ++c) {
      T* __restrict gwa = acc.data() + c * D;
      const int64_t i0 = M * c / nchunks, i1 = M * (c + 1) / nchunks;
      for (int64_t i = i0; i < i1; ++i) {
        const T* __restrict xi = x + i * D;
        const T* __restrict gi = gy + i * D;
        T* __restrict go = gx + i * D;
        const T r = rstd[i];
        T dot = T(0);
#pragma omp simd reduction(+ : dot)
        for (int64_t d = 0; d < D; ++d) {
          dot += gi[d] * w[d] * xi[d];
          gwa[d] += gi[d] * xi[d] * r;
        }
        const T cf = dot * r * r * r / T(D);
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) go[d] = gi[d] * w[d] * r - xi[d] * cf;
      }
    }
  });
  for (int64_t d = 0; d < D; ++d) {
    T s = T(0);
    for (int64_t c = 0; c < nchunks; ++c) s += acc[c * D + d];
    gw[d] = s;
  }
}

// ---------------------------------------------------------------- wrappers
static at::Tensor unit_last(const at::Tensor& t) { return t.stride(-1) == 1 ? t : t.contiguous(); }
template <typename T> static CView<T> cview(const at::Tensor& t) {
  return CView<T>{t.data_ptr<T>(), t.stride(0), t.stride(1)};
}
template <typename T> static MView<T> mview(const at::Tensor& t) {
  TORCH_CHECK(t.stride(-1) == 1, "output views need unit last stride");
  return MView<T>{t.data_ptr<T>(), t.stride(0), t.stride(1)};
}
template <typename T> static const T* optr(const at::Tensor& t) { return t.defined() ? t.data_ptr<T>() : nullptr; }
static at::Tensor opt(const std::optional<at::Tensor>& t) {
  return (t.has_value() && t->defined()) ? t->contiguous() : at::Tensor();
}
static void check3(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.dim() == 3, name, " must be 3-D (B, L, C)");
  TORCH_CHECK(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, name, ": float32/float64 only");
}
#define RD_DISPATCH(st, ...)                                     \
  if ((st) == at::kFloat) { using T = float; __VA_ARGS__; }      \
  else { using T = double; __VA_ARGS__; }

std::tuple<at::Tensor, at::Tensor> scan_fwd(
    const at::Tensor& u_, const at::Tensor& low_, const at::Tensor& Wdt_, const at::Tensor& dbias_,
    const at::Tensor& A_log_, const at::Tensor& B_, const at::Tensor& C_, const at::Tensor& D_,
    const at::Tensor& z_, const std::optional<at::Tensor>& h0_, bool return_last) {
  check3(u_, "u"); check3(low_, "dt_low"); check3(B_, "B"); check3(C_, "C"); check3(z_, "z");
  auto u = unit_last(u_), low = unit_last(low_), Bm = unit_last(B_), Cm = unit_last(C_), z = unit_last(z_);
  auto A_log = A_log_.contiguous(), Dv = D_.contiguous(), Wdt = Wdt_.contiguous(), dbias = dbias_.contiguous();
  const int64_t Bsz = u.size(0), L = u.size(1), D = u.size(2), N = A_log.size(1), R = Wdt.size(1);
  TORCH_CHECK(A_log.size(0) == D && Bm.size(2) == N && Cm.size(2) == N && low.size(2) == R, "shape mismatch");
  auto out = at::empty({Bsz, L, D}, u.options());
  at::Tensor hlast = return_last ? at::empty({Bsz, D, N}, u.options()) : at::empty({0}, u.options());
  at::Tensor h0 = opt(h0_);
  RD_DISPATCH(u.scalar_type(), {
    ScanParams<T> P(D, N, R, A_log.data_ptr<T>(), Wdt.data_ptr<T>(), dbias.data_ptr<T>(), Dv.data_ptr<T>());
    scan_fwd_kernel<T>(Bsz, L, P, cview<T>(u), cview<T>(low), cview<T>(Bm), cview<T>(Cm), cview<T>(z),
                       optr<T>(h0), out.data_ptr<T>(), return_last ? hlast.data_ptr<T>() : nullptr);
  });
  return {out, hlast};
}

// returns (gu, gA_log, gWdt, gbias, gD); writes gz, g_dt_low, gB, gC into the given views
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> scan_bwd(
    const at::Tensor& u_, const at::Tensor& low_, const at::Tensor& Wdt_, const at::Tensor& dbias_,
    const at::Tensor& A_log_, const at::Tensor& B_, const at::Tensor& C_, const at::Tensor& D_,
    const at::Tensor& z_, const std::optional<at::Tensor>& h0_, const at::Tensor& gout_,
    at::Tensor gz, at::Tensor glow, at::Tensor gB, at::Tensor gC) {
  auto u = unit_last(u_), low = unit_last(low_), Bm = unit_last(B_), Cm = unit_last(C_), z = unit_last(z_);
  auto A_log = A_log_.contiguous(), Dv = D_.contiguous(), Wdt = Wdt_.contiguous(), dbias = dbias_.contiguous();
  auto gout = gout_.contiguous();
  const int64_t Bsz = u.size(0), L = u.size(1), D = u.size(2), N = A_log.size(1), R = Wdt.size(1);
  auto gu = at::empty({Bsz, L, D}, u.options());
  auto gA = at::empty({D, N}, u.options());
  auto gW = at::empty({D, R}, u.options());
  auto gb = at::empty({D}, u.options());
  auto gD = at::empty({D}, u.options());
  at::Tensor h0 = opt(h0_);
  RD_DISPATCH(u.scalar_type(), {
    ScanParams<T> P(D, N, R, A_log.data_ptr<T>(), Wdt.data_ptr<T>(), dbias.data_ptr<T>(), Dv.data_ptr<T>());
    scan_bwd_kernel<T>(Bsz, L, P, cview<T>(u), cview<T>(low), cview<T>(Bm), cview<T>(Cm), cview<T>(z),
                       optr<T>(h0), gout.data_ptr<T>(), gu.data_ptr<T>(), mview<T>(gz), mview<T>(glow),
                       mview<T>(gB), mview<T>(gC), gA.data_ptr<T>(), gW.data_ptr<T>(),
                       gb.data_ptr<T>(), gD.data_ptr<T>());
  });
  return {gu, gA, gW, gb, gD};
}

std::tuple<at::Tensor, at::Tensor> conv_fwd(
    const at::Tensor& x_, const at::Tensor& w_, const at::Tensor& b_, const std::optional<at::Tensor>& mask_,
    const std::optional<at::Tensor>& state_, bool return_state) {
  check3(x_, "x");
  auto x = unit_last(x_), w = w_.contiguous(), bias = b_.contiguous();
  const int64_t Bsz = x.size(0), L = x.size(1), D = x.size(2), K = w.size(-1);
  auto out = at::empty({Bsz, L, D}, x.options());
  at::Tensor ns = return_state ? at::empty({Bsz, D, K - 1}, x.options()) : at::empty({0}, x.options());
  at::Tensor mask = opt(mask_), state = opt(state_);
  RD_DISPATCH(x.scalar_type(), {
    conv_fwd_kernel<T>(Bsz, L, D, K, cview<T>(x), w.data_ptr<T>(), bias.data_ptr<T>(), optr<T>(mask),
                       optr<T>(state), out.data_ptr<T>(), return_state ? ns.data_ptr<T>() : nullptr);
  });
  return {out, ns};
}

std::tuple<at::Tensor, at::Tensor> conv_bwd(
    const at::Tensor& x_, const at::Tensor& w_, const at::Tensor& b_, const std::optional<at::Tensor>& mask_,
    const std::optional<at::Tensor>& state_, const at::Tensor& gout_, at::Tensor gx) {
  auto x = unit_last(x_), w = w_.contiguous(), bias = b_.contiguous(), gout = gout_.contiguous();
  const int64_t Bsz = x.size(0), L = x.size(1), D = x.size(2), K = w.size(-1);
  auto gw = at::empty({D, K}, x.options());
  auto gb = at::empty({D}, x.options());
  at::Tensor mask = opt(mask_), state = opt(state_);
  RD_DISPATCH(x.scalar_type(), {
    conv_bwd_kernel<T>(Bsz, L, D, K, cview<T>(x), w.data_ptr<T>(), bias.data_ptr<T>(), optr<T>(mask),
                       optr<T>(state), gout.data_ptr<T>(), mview<T>(gx), gw.data_ptr<T>(), gb.data_ptr<T>());
  });
  return {gw, gb};
}

std::tuple<at::Tensor, at::Tensor> rms_fwd(const at::Tensor& x_, const at::Tensor& w_, double eps, bool save) {
  TORCH_CHECK(x_.device().is_cpu() && (x_.scalar_type() == at::kFloat || x_.scalar_type() == at::kDouble),
              "rms_fwd: CPU float32/float64 only");
  auto x = x_.contiguous(), w = w_.contiguous();
  const int64_t D = x.size(-1), M = x.numel() / std::max<int64_t>(1, D);
  auto y = at::empty_like(x);
  at::Tensor rstd = save ? at::empty({M}, x.options()) : at::empty({0}, x.options());
  RD_DISPATCH(x.scalar_type(), {
    rms_fwd_kernel<T>(M, D, x.data_ptr<T>(), w.data_ptr<T>(), (T)eps, y.data_ptr<T>(),
                      save ? rstd.data_ptr<T>() : nullptr);
  });
  return {y, rstd};
}

std::tuple<at::Tensor, at::Tensor> rms_bwd(const at::Tensor& x_, const at::Tensor& w_, const at::Tensor& rstd,
                                           const at::Tensor& gy_) {
  auto x = x_.contiguous(), w = w_.contiguous(), gy = gy_.contiguous();
  const int64_t D = x.size(-1), M = x.numel() / std::max<int64_t>(1, D);
  auto gx = at::empty_like(x);
  auto gw = at::empty({D}, x.options());
  RD_DISPATCH(x.scalar_type(), {
    rms_bwd_kernel<T>(M, D, x.data_ptr<T>(), w.data_ptr<T>(), rstd.data_ptr<T>(), gy.data_ptr<T>(),
                      gx.data_ptr<T>(), gw.data_ptr<T>());
  });
  return {gx, gw};
}

// ---------------------------------------------------------------- fused inference stack
// The whole Mamba stack without autograd, in one call: for each layer
// x = x + out_proj(mixer(RMSNorm(x))), then the final RMSNorm. params: 10 tensors per layer
// (norm_w, in_proj.weight, conv1d.weight, conv1d.bias, x_proj.weight, dt_proj.weight,
// dt_proj.bias, A_log, D, out_proj.weight), read as they are (nothing cached between calls).
std::tuple<at::Tensor, std::vector<at::Tensor>, std::vector<at::Tensor>> stack_fwd(
    const at::Tensor& x_, at::TensorList params, const at::Tensor& norm_f, double eps,
    const std::optional<at::Tensor>& mask_, at::TensorList conv_states, at::TensorList ssm_states, bool return_state) {
  check3(x_, "x");
  constexpr int64_t NP = 10;
  const int64_t nl = (int64_t)params.size() / NP;
  TORCH_CHECK((int64_t)params.size() == NP * nl, "stack_fwd: expected 10 tensors per layer");
  const bool has_state = conv_states.size() > 0;
  TORCH_CHECK(!has_state || ((int64_t)conv_states.size() == nl && (int64_t)ssm_states.size() == nl), "bad states");
  at::Tensor x = x_.contiguous();
  const int64_t Bsz = x.size(0), L = x.size(1), d = x.size(2), M = Bsz * L;
  at::Tensor mask = opt(mask_);
  std::vector<at::Tensor> ncs, nss;
  auto normed = at::empty({M, d}, x.options());
  for (int64_t l = 0; l < nl; ++l) {
    const at::Tensor* P_ = params.data() + NP * l;
    at::Tensor norm_w = P_[0].contiguous(), conv_w = P_[2].contiguous(), conv_b = P_[3].contiguous();
    at::Tensor dt_w = P_[5].contiguous(), dt_b = P_[6].contiguous(), A_log = P_[7].contiguous(), Dv = P_[8].contiguous();
    const at::Tensor& in_w = P_[1];
    const at::Tensor& x_w = P_[4];
    const at::Tensor& out_w = P_[9];
    const int64_t di = in_w.size(0) / 2, N = A_log.size(1), R = dt_w.size(1), K = conv_w.size(-1);
    at::Tensor cst, sst;
    if (has_state) { cst = conv_states[l].contiguous(); sst = ssm_states[l].contiguous(); }
    auto u = at::empty({Bsz, L, di}, x.options());
    auto y = at::empty({Bsz, L, di}, x.options());
    at::Tensor c1 = return_state ? at::empty({Bsz, di, K - 1}, x.options()) : at::Tensor();
    at::Tensor s1 = return_state ? at::empty({Bsz, di, N}, x.options()) : at::Tensor();
    RD_DISPATCH(x.scalar_type(), {
      rms_fwd_kernel<T>(M, d, x.data_ptr<T>(), norm_w.data_ptr<T>(), (T)eps, normed.data_ptr<T>(), nullptr);
      at::Tensor xz = at::mm(normed, in_w.t());  // (M, 2 di)
      const T* xzp = xz.data_ptr<T>();
      conv_fwd_kernel<T>(Bsz, L, di, K, CView<T>{xzp, L * 2 * di, 2 * di}, conv_w.data_ptr<T>(), conv_b.data_ptr<T>(),
                         optr<T>(mask), optr<T>(cst), u.data_ptr<T>(), return_state ? c1.data_ptr<T>() : nullptr);
      at::Tensor xdbl = at::mm(u.view({M, di}), x_w.t());  // (M, R + 2N)
      const T* xd = xdbl.data_ptr<T>();
      const int64_t Q = R + 2 * N;
      ScanParams<T> P(di, N, R, A_log.data_ptr<T>(), dt_w.data_ptr<T>(), dt_b.data_ptr<T>(), Dv.data_ptr<T>());
      scan_fwd_kernel<T>(Bsz, L, P, CView<T>{u.data_ptr<T>(), L * di, di}, CView<T>{xd, L * Q, Q},
                         CView<T>{xd + R, L * Q, Q}, CView<T>{xd + R + N, L * Q, Q},
                         CView<T>{xzp + di, L * 2 * di, 2 * di}, optr<T>(sst), y.data_ptr<T>(),
                         return_state ? s1.data_ptr<T>() : nullptr);
    });
    x = at::addmm(x.view({M, d}), y.view({M, di}), out_w.t()).view({Bsz, L, d});
    if (return_state) { ncs.push_back(c1); nss.push_back(s1); }
  }
  auto out = at::empty_like(x);
  RD_DISPATCH(x.scalar_type(), {
    rms_fwd_kernel<T>(M, d, x.data_ptr<T>(), norm_f.contiguous().data_ptr<T>(), (T)eps, out.data_ptr<T>(), nullptr);
  });
  return {out, ncs, nss};
}

}  // namespace rdssm

TORCH_LIBRARY(robodreamer_ssm, m) {
  m.def("scan_fwd(Tensor u, Tensor dt_low, Tensor dt_weight, Tensor dt_bias, Tensor A_log, Tensor B, "
        "Tensor C, Tensor D, Tensor z, Tensor? h0, bool return_last) -> (Tensor, Tensor)", &rdssm::scan_fwd);
  m.def("scan_bwd(Tensor u, Tensor dt_low, Tensor dt_weight, Tensor dt_bias, Tensor A_log, Tensor B, "
        "Tensor C, Tensor D, Tensor z, Tensor? h0, Tensor gout, Tensor(a!) gz, Tensor(b!) g_dt_low, "
        "Tensor(c!) gB, Tensor(d!) gC) -> (Tensor, Tensor, Tensor, Tensor, Tensor)", &rdssm::scan_bwd);
  m.def("conv_fwd(Tensor x, Tensor weight, Tensor bias, Tensor? mask, Tensor? state, bool return_state) "
        "-> (Tensor, Tensor)", &rdssm::conv_fwd);
  m.def("conv_bwd(Tensor x, Tensor weight, Tensor bias, Tensor? mask, Tensor? state, Tensor gout, "
        "Tensor(a!) gx) -> (Tensor, Tensor)", &rdssm::conv_bwd);
  m.def("rms_fwd(Tensor x, Tensor weight, float eps, bool save) -> (Tensor, Tensor)", &rdssm::rms_fwd);
  m.def("rms_bwd(Tensor x, Tensor weight, Tensor rstd, Tensor gy) -> (Tensor, Tensor)", &rdssm::rms_bwd);
  m.def("stack_fwd(Tensor x, Tensor[] params, Tensor norm_f, float eps, Tensor? mask, "
        "Tensor[] conv_states, Tensor[] ssm_states, bool return_state) -> (Tensor, Tensor[], Tensor[])",
        &rdssm::stack_fwd);
}
