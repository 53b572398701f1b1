// The loops over a sampling plan, compiled once per instruction set: RECTONNX_ISA_NS names
// the namespace (generic: baseline SSE2, 4-float vectors; avx2: -mavx2 -mfma, 8-float
// vectors). GCC / Clang vector extensions keep one source for both.
#include <algorithm>
#include <cstring>
#include <memory>
#include <vector>

#include "impl.h"

#ifndef RECTONNX_ISA_NS
#error "RECTONNX_ISA_NS must name the instruction set's namespace"
#endif
#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace rectonnx {
namespace RECTONNX_ISA_NS {

namespace {

#if defined(__AVX__)
constexpr int kVecBytes = 32;
#else
constexpr int kVecBytes = 16;
#endif
constexpr int VL = kVecBytes / 4;
typedef float vf __attribute__((vector_size(kVecBytes)));
typedef float vfu __attribute__((vector_size(kVecBytes), aligned(4), __may_alias__));

inline vf load(const float* p) { return *reinterpret_cast<const vfu*>(p); }
inline void store(float* p, vf v) { *reinterpret_cast<vfu*>(p) = v; }
inline vf bcast(float s) {  // (vf{} + s would add a real 0.0 first)
#if defined(__AVX__)
  return vf(_mm256_set1_ps(s));  // one vbroadcastss (a lane loop compiles to two)
#else
  vf r;
  for (int i = 0; i < VL; ++i) r[i] = s;
  return r;
#endif
}

// ---------------------------------------------------------------------------------------
// Transposes: dst[j * ds + i] = src[i * ss + j] for i < rows, j < cols (8 x 8 blocks
// through registers with AVX2)

void transpose(const float* src, int64_t ss, float* dst, int64_t ds, int64_t rows,
               int64_t cols) {
  constexpr int64_t B = 8;
  for (int64_t i0 = 0; i0 < rows; i0 += B) {
    const int64_t rn = std::min(B, rows - i0);
    for (int64_t j0 = 0; j0 < cols; j0 += B) {
      const int64_t cn = std::min(B, cols - j0);
#if defined(__AVX2__)
      if (rn == B && cn == B) {
        const float* s = src + i0 * ss + j0;
        __m256 r[8];
        for (int k = 0; k < 8; ++k) r[k] = _mm256_loadu_ps(s + k * ss);
        const __m256 t0 = _mm256_unpacklo_ps(r[0], r[1]), t1 = _mm256_unpackhi_ps(r[0], r[1]);
        const __m256 t2 = _mm256_unpacklo_ps(r[2], r[3]), t3 = _mm256_unpackhi_ps(r[2], r[3]);
        const __m256 t4 = _mm256_unpacklo_ps(r[4], r[5]), t5 = _mm256_unpackhi_ps(r[4], r[5]);
        const __m256 t6 = _mm256_unpacklo_ps(r[6], r[7]), t7 = _mm256_unpackhi_ps(r[6], r[7]);
        const __m256 u0 = _mm256_shuffle_ps(t0, t2, 0x44), u1 = _mm256_shuffle_ps(t0, t2, 0xEE);
        const __m256 u2 = _mm256_shuffle_ps(t1, t3, 0x44), u3 = _mm256_shuffle_ps(t1, t3, 0xEE);
        const __m256 u4 = _mm256_shuffle_ps(t4, t6, 0x44), u5 = _mm256_shuffle_ps(t4, t6, 0xEE);
        const __m256 u6 = _mm256_shuffle_ps(t5, t7, 0x44), u7 = _mm256_shuffle_ps(t5, t7, 0xEE);
        float* d = dst + j0 * ds + i0;
        _mm256_storeu_ps(d + 0 * ds, _mm256_permute2f128_ps(u0, u4, 0x20));
        _mm256_storeu_ps(d + 1 * ds, _mm256_permute2f128_ps(u1, u5, 0x20));
        _mm256_storeu_ps(d + 2 * ds, _mm256_permute2f128_ps(u2, u6, 0x20));
        _mm256_storeu_ps(d + 3 * ds, _mm256_permute2f128_ps(u3, u7, 0x20));
        _mm256_storeu_ps(d + 4 * ds, _mm256_permute2f128_ps(u0, u4, 0x31));
        _mm256_storeu_ps(d + 5 * ds, _mm256_permute2f128_ps(u1, u5, 0x31));
        _mm256_storeu_ps(d + 6 * ds, _mm256_permute2f128_ps(u2, u6, 0x31));
        _mm256_storeu_ps(d + 7 * ds, _mm256_permute2f128_ps(u3, u7, 0x31));
        continue;
      }
#endif
      for (int64_t i = 0; i < rn; ++i)
        for (int64_t j = 0; j < cn; ++j) dst[(j0 + j) * ds + i0 + i] = src[(i0 + i) * ss + j0 + j];
    }
  }
}

// NCHW -> NHWC of one image row (all channels), the loops' channels-last input
void to_nhwc_row(const float* x, int64_t C, int64_t H, int64_t W, int64_t y, float* dst) {
  transpose(x + y * W, H * W, dst + y * W * C, C, C, W);
}

// The loops' channels-last input: x itself where it is channels-last already, else a copy
// in `scratch` (the process-wide pool)
const float* channels_last_input(const float* x, int64_t batch, int64_t C, int64_t H,
                                 int64_t W, bool channels_last, const Parallel& par,
                                 std::unique_ptr<Scratch>* scratch) {
  if (channels_last) return x;
  scratch->reset(new Scratch(size_t(batch * H * W * C)));
  float* dst = (*scratch)->get();
  parallel_for(par, size_t(batch * H), [&](size_t i) {
    const int64_t b = int64_t(i) / H, y = int64_t(i) % H;
    to_nhwc_row(x + b * C * H * W, C, H, W, y, dst + b * H * W * C);
  });
  return dst;
}

// A block of pn output pixels' O channels ([p][o]) into y: rows as they are where y is
// channels-last (B, P, O), else transposed into its planes (B, O, P)
void write_tile(const float* tile, float* y, int64_t b, int64_t p0, int64_t pn, int64_t O,
                int64_t P, bool channels_last) {
  if (channels_last)
    std::memcpy(y + (b * P + p0) * O, tile, size_t(pn * O) * sizeof(float));
  else
    transpose(tile, O, y + b * O * P + p0, P, pn, O);
}

// f on every one of n floats, a vector at a time (the rest one at a time in a vector)
template <class F>
inline void each(float* y, int64_t n, F f) {
  int64_t i = 0;
  for (; i + VL <= n; i += VL) store(y + i, f(load(y + i)));
  for (; i < n; ++i) y[i] = f(bcast(y[i]))[0];
}

// v < lo ? lo : v and v > hi ? hi : v, lane by lane (a NaN stays NaN, as in ONNX)
inline vf at_least(vf v, vf lo) { return v < lo ? lo : v; }
inline vf at_most(vf v, vf hi) { return v > hi ? hi : v; }

// The window's activation on n outputs, in place (ONNX's semantics), in vectors: scalar
// loops with conditionals compiled to branches (HardSwish then cost 5.6 ms on a 96 x 120 x
// 160 output, as much as the convolution).
void activate(float* y, int64_t n, const Window& w) {
  const vf a = bcast(w.activation_params[0]), b = bcast(w.activation_params[1]);
  const vf zero = bcast(0.0f), one = bcast(1.0f), sixth = bcast(1.0f / 6.0f),
           half = bcast(0.5f);
  switch (w.activation) {
    case Activation::kNone:
      return;
    case Activation::kRelu:
      each(y, n, [&](vf v) { return at_least(v, zero); });
      return;
    case Activation::kLeakyRelu:
      each(y, n, [&](vf v) { return v < zero ? a * v : v; });
      return;
    case Activation::kClip:
      each(y, n, [&](vf v) { return at_most(at_least(v, a), b); });
      return;
    case Activation::kHardSigmoid:
      each(y, n, [&](vf v) { return at_most(at_least(a * v + b, zero), one); });
      return;
    case Activation::kHardSwish:  // x * HardSigmoid(x) with alpha 1/6, beta 0.5
      each(y, n, [&](vf v) { return v * at_most(at_least(v * sixth + half, zero), one); });
      return;
  }
}

// ---------------------------------------------------------------------------------------
// Fused depthwise conv of one output pixel: channels [c0, c1) of offset group g, channel
// c0 + i written to out[i]

template <int R>
inline void dw_vectors(const float* xn, int64_t C, const int32_t* base, const float* w4,
                       int64_t K, int64_t sx, int64_t sy, const float* wt, int64_t O,
                       const float* bias, int64_t c0, float* out) {
  vf acc[R];
  for (int r = 0; r < R; ++r) acc[r] = load(bias + c0 + r * VL);
  for (int64_t t = 0; t < K; ++t) {
    const float* r0 = xn + int64_t(base[t]) * C + c0;
    const float* r1 = r0 + sx;
    const float* r2 = r0 + sy;
    const float* r3 = r2 + sx;
    const vf a = bcast(w4[4 * t]), b = bcast(w4[4 * t + 1]), c = bcast(w4[4 * t + 2]),
             d = bcast(w4[4 * t + 3]);
    const float* wr = wt + t * O + c0;
    for (int r = 0; r < R; ++r) {
      const vf s = a * load(r0 + r * VL) + b * load(r1 + r * VL) + c * load(r2 + r * VL) +
                   d * load(r3 + r * VL);
      acc[r] += load(wr + r * VL) * s;
    }
  }
  for (int r = 0; r < R; ++r) store(out + r * VL, acc[r]);
}

inline void dw_scalar(const float* xn, int64_t C, const int32_t* base, const float* w4,
                      int64_t K, int64_t sx, int64_t sy, const float* wt, int64_t O,
                      const float* bias, int64_t c0, int64_t c1, float* out) {
  for (int64_t c = c0; c < c1; ++c) {
    float acc = bias[c];
    for (int64_t t = 0; t < K; ++t) {
      const float* r0 = xn + int64_t(base[t]) * C + c;
      const float s = w4[4 * t] * r0[0] + w4[4 * t + 1] * r0[sx] + w4[4 * t + 2] * r0[sy] +
                      w4[4 * t + 3] * r0[sy + sx];
      acc += wt[t * O + c] * s;
    }
    out[c - c0] = acc;
  }
}

// Samples of one output pixel, channels [c0, c1): s[t * C + c] (the general conv's input).
inline void sample_pixel(const float* xn, int64_t C, const int32_t* base, const float* w4,
                         int64_t K, int64_t sx, int64_t sy, int64_t c0, int64_t c1,
                         float* s) {
  for (int64_t t = 0; t < K; ++t) {
    const float* r0 = xn + int64_t(base[t]) * C;
    const float* r1 = r0 + sx;
    const float* r2 = r0 + sy;
    const float* r3 = r2 + sx;
    const float a = w4[4 * t], b = w4[4 * t + 1], c = w4[4 * t + 2], d = w4[4 * t + 3];
    const vf va = bcast(a), vb = bcast(b), vc = bcast(c), vd = bcast(d);
    float* st = s + t * C;
    int64_t k = c0;
    for (; k + VL <= c1; k += VL)
      store(st + k, va * load(r0 + k) + vb * load(r1 + k) + vc * load(r2 + k) +
                        vd * load(r3 + k));
    for (; k < c1; ++k) st[k] = a * r0[k] + b * r1[k] + c * r2[k] + d * r3[k];
  }
}

// Few-channel inputs (stems, C <= 4): every pixel's channels padded with zeros to one
// 4-float vector (a copy from NCHW or from channels-last rows), so each bilinear corner is
// one load.
typedef float v4 __attribute__((vector_size(16)));
typedef float v4u __attribute__((vector_size(16), aligned(4), __may_alias__));

const float* padded4_input(const float* x, int64_t batch, int64_t C, int64_t H, int64_t W,
                           bool channels_last, const Parallel& par,
                           std::unique_ptr<Scratch>* scratch) {
  scratch->reset(new Scratch(size_t(batch * H * W * 4)));
  float* dst = (*scratch)->get();
  parallel_for(par, size_t(batch * H), [&](size_t i) {
    const int64_t b = int64_t(i) / H, y = int64_t(i) % H;
    float* d = dst + (b * H + y) * W * 4;
    for (int64_t xx = 0; xx < W; ++xx)
      for (int64_t c = 0; c < 4; ++c)
        d[xx * 4 + c] = c >= C ? 0.0f
                        : channels_last ? x[((b * H + y) * W + xx) * C + c]
                                        : x[((b * C + c) * H + y) * W + xx];
  });
  return dst;
}

// The samples of one output pixel of a few-channel input (padded4_input's rows, sx4 / sy4
// its corner strides): s[t * C + c]. Each tap stores a whole vector; the next tap's store
// overwrites its padding lanes, so s needs 4 - C floats of slack past K * C.
inline void sample_pixel4(const float* x4, int64_t C, const int32_t* base, const float* w4,
                          int64_t K, int64_t sx4, int64_t sy4, float* s) {
  for (int64_t t = 0; t < K; ++t) {
    const float* r0 = x4 + int64_t(base[t]) * 4;
    const v4 v = w4[4 * t] * *reinterpret_cast<const v4u*>(r0) +
                 w4[4 * t + 1] * *reinterpret_cast<const v4u*>(r0 + sx4) +
                 w4[4 * t + 2] * *reinterpret_cast<const v4u*>(r0 + sy4) +
                 w4[4 * t + 3] * *reinterpret_cast<const v4u*>(r0 + sy4 + sx4);
    *reinterpret_cast<v4u*>(s + t * C) = v;
  }
}

// A one-group layer's product for NP pixels (their samples s + n * ps, the K * C products'
// index k = t * C + ci running over both) and output channels [o0, o0 + R * VL): each
// weight vector loaded once for the NP pixels, one flat loop over k
template <int R, int NP>
inline void mac_flat(const float* s, int64_t nk, int64_t ps, const float* w, int64_t O,
                     const float* bias, int64_t o0, float* out) {
  vf acc[NP][R];
  for (int n = 0; n < NP; ++n)
    for (int q = 0; q < R; ++q) acc[n][q] = load(bias + o0 + q * VL);
  const float* wk = w + o0;
  for (int64_t k = 0; k < nk; ++k, wk += O) {
    vf wv[R];
    for (int q = 0; q < R; ++q) wv[q] = load(wk + q * VL);
    for (int n = 0; n < NP; ++n) {
      const vf v = bcast(s[n * ps + k]);
      for (int q = 0; q < R; ++q) acc[n][q] += v * wv[q];
    }
  }
  for (int n = 0; n < NP; ++n)
    for (int q = 0; q < R; ++q) store(out + n * O + o0 + q * VL, acc[n][q]);
}

// A group's product for NP pixels (their samples s + n * ps, [t][c]) and output
// channels [o0, o0 + R * VL): out[n * O + o] = bias[o] + sum_{t, ci} s[t][ci] w[t][ci][o]
// (w: the group's weights, [t][ci][og])
template <int R, int NP>
inline void mac_vectors(const float* s, int64_t K, int64_t C, int64_t ps, int64_t cg,
                        const float* w, int64_t og, const float* bias, int64_t o0, float* out,
                        int64_t O) {
  vf acc[NP][R];
  for (int n = 0; n < NP; ++n)
    for (int q = 0; q < R; ++q) acc[n][q] = load(bias + o0 + q * VL);
  for (int64_t t = 0; t < K; ++t) {
    const float* st = s + t * C;
    const float* wt = w + t * cg * og + o0;
    for (int64_t ci = 0; ci < cg; ++ci) {
      vf wv[R];
      for (int q = 0; q < R; ++q) wv[q] = load(wt + ci * og + q * VL);
      for (int n = 0; n < NP; ++n) {
        const vf v = bcast(st[n * ps + ci]);
        for (int q = 0; q < R; ++q) acc[n][q] += v * wv[q];
      }
    }
  }
  for (int n = 0; n < NP; ++n)
    for (int q = 0; q < R; ++q) store(out + n * O + o0 + q * VL, acc[n][q]);
}

inline void mac_scalar(const float* s, int64_t K, int64_t C, int64_t ps, int64_t cg,
                       const float* w, int64_t og, const float* bias, int64_t o0, float* out,
                       int64_t O, int np) {
  for (int n = 0; n < np; ++n)
    for (int64_t o = o0; o < og; ++o) {
      float acc = bias[o];
      for (int64_t t = 0; t < K; ++t)
        for (int64_t ci = 0; ci < cg; ++ci)
          acc += w[(t * cg + ci) * og + o] * s[n * ps + t * C + ci];
      out[n * O + o] = acc;
    }
}

// mac_flat over all O output channels for NP pixels: blocks of R vectors (NP * R
// accumulators + R weights + a broadcast within 16 registers), then single vectors, then
// the channels left over a vector
template <int NP>
inline void mac_flat_all(const float* s, int64_t K, int64_t C, int64_t ps, const float* w,
                         int64_t O, const float* bias, float* out) {
  constexpr int R = NP >= 3 ? 2 : 4;
  int64_t o = 0;
  for (; o + R * VL <= O; o += R * VL) mac_flat<R, NP>(s, ps, ps, w, O, bias, o, out);
  for (; o + VL <= O; o += VL) mac_flat<1, NP>(s, ps, ps, w, O, bias, o, out);
  if (o < O) mac_scalar(s, K, C, ps, C, w, O, bias, o, out, O, NP);
}

// One output pixel of RectSum, channels [c0, c0 + R * VL): out[o] = bias[o] + sum_t the
// bilinear sample of tap t's block (channels t * O + o of the channels-last rows)
template <int R>
inline void sum_vectors(const float* xn, int64_t C, const int32_t* base, const float* w4,
                        int64_t K, int64_t sx, int64_t sy, int64_t O, const float* bias,
                        int64_t c0, float* out) {
  vf acc[R];
  for (int q = 0; q < R; ++q) acc[q] = load(bias + c0 + q * VL);
  for (int64_t t = 0; t < K; ++t) {
    const float* r0 = xn + int64_t(base[t]) * C + t * O + c0;
    const float* r1 = r0 + sx;
    const float* r2 = r0 + sy;
    const float* r3 = r2 + sx;
    const vf va = bcast(w4[4 * t]), vb = bcast(w4[4 * t + 1]), vc = bcast(w4[4 * t + 2]),
             vd = bcast(w4[4 * t + 3]);
    for (int q = 0; q < R; ++q)
      acc[q] += va * load(r0 + q * VL) + vb * load(r1 + q * VL) + vc * load(r2 + q * VL) +
                vd * load(r3 + q * VL);
  }
  for (int q = 0; q < R; ++q) store(out + c0 + q * VL, acc[q]);
}

// One output location of a gather, channels [c0, c0 + R * VL): out[c] = sum_f wt[f] *
// xn[ix[f] * C + c] (channels-last rows)
template <int R>
inline void gather_vectors(const float* xn, int64_t C, const int32_t* ix, const float* wt,
                           int64_t F, int64_t c0, float* out) {
  vf acc[R];
  for (int q = 0; q < R; ++q) acc[q] = bcast(0.0f);
  for (int64_t f = 0; f < F; ++f) {
    const float* row = xn + int64_t(ix[f]) * C + c0;
    const vf w = bcast(wt[f]);
    for (int q = 0; q < R; ++q) acc[q] += w * load(row + q * VL);
  }
  for (int q = 0; q < R; ++q) store(out + c0 + q * VL, acc[q]);
}

}  // namespace

// The depthwise layers' loop (one input channel a group): tasks over (image, band of
// channels, block of pixels), so that the input a band reads (its channels over the rows
// the block's taps reach) stays in a core's cache while the pixels walk over it, however
// wide the layer (with every channel a task, a 960-channel layer's tasks held 16 pixels
// each and re-read their rows from L3: 27.5 cycles a tap and chunk against 20-23 for 96
// channels). Within a block each pixel's chunks of 32 channels in turn: its plan entries
// and the input around its taps come into L1 once for all of them (the chunks outside,
// each walking the block, took 1.04-1.27x the time on 96 channels: docs/kernels.md,
// "Loop order")
void depthwise_conv(const ConvArgs& a, const float* xs) {
  const Geometry& g = *a.geo;
  const Plan& plan = *a.plan;
  const int64_t C = g.channels, H = g.in_h, W = g.in_w, O = a.out_c;
  const int64_t K = g.win.taps(), P = g.pixels(), G = g.win.offset_group, cpg = C / G;
  const int64_t sx = plan.ox * C, sy = plan.oy * C;
  // a band: all of an offset group's channels up to 128 (the loop as it was before bands),
  // else 64 (two chunks of 32)
  const int64_t band_c = cpg <= 128 ? cpg : 64;
  const int64_t per_group = (cpg + band_c - 1) / band_c, bands = G * per_group;
  const int64_t block = std::max<int64_t>(8, std::min<int64_t>(256, 16384 / band_c));
  const int64_t blocks = (P + block - 1) / block;
  parallel_for(*a.par, size_t(a.batch * bands * blocks), [&](size_t task) {
    const int64_t b = int64_t(task) / (bands * blocks);
    const int64_t band = (int64_t(task) / blocks) % bands, p0 = (int64_t(task) % blocks) * block;
    const int64_t pn = std::min(block, P - p0);
    const int64_t gi = band / per_group;
    const int64_t c0 = gi * cpg + (band % per_group) * band_c;
    const int64_t c1 = std::min(c0 + band_c, (gi + 1) * cpg), cw = c1 - c0;
    const int64_t cam = b % plan.cameras;
    const float* xn = xs + b * H * W * C;
    AlignedFloats tile = aligned_floats(size_t(pn * cw));  // [p][c - c0]
    const size_t e0 = plan.entry(cam, gi) + size_t(p0 * K);
    for (int64_t p = 0; p < pn; ++p) {
      const size_t e = e0 + size_t(p * K);
      const int32_t* base = plan.base.data() + e;
      const float* w4 = plan.weight.data() + 4 * e;
      for (int64_t c = c0; c < c1;) {
        const int64_t r = std::min<int64_t>(4, (c1 - c) / VL);
        float* out = tile.get() + p * cw + (c - c0);
        switch (r) {
          case 4: dw_vectors<4>(xn, C, base, w4, K, sx, sy, a.wt, O, a.bias, c, out); break;
          case 3: dw_vectors<3>(xn, C, base, w4, K, sx, sy, a.wt, O, a.bias, c, out); break;
          case 2: dw_vectors<2>(xn, C, base, w4, K, sx, sy, a.wt, O, a.bias, c, out); break;
          case 1: dw_vectors<1>(xn, C, base, w4, K, sx, sy, a.wt, O, a.bias, c, out); break;
          default: dw_scalar(xn, C, base, w4, K, sx, sy, a.wt, O, a.bias, c, c1, out);
        }
        c = r ? c + r * VL : c1;
      }
    }
    activate(tile.get(), pn * cw, g.win);
    if (g.win.channels_last) {
      for (int64_t p = 0; p < pn; ++p)
        std::memcpy(a.y + (b * P + p0 + p) * O + c0, tile.get() + p * cw,
                    size_t(cw) * sizeof(float));
    } else {
      transpose(tile.get(), cw, a.y + (b * O + c0) * P + p0, P, pn, cw);
    }
  });
}

void rect_conv(const ConvArgs& a) {
  const Geometry& g = *a.geo;
  const Plan& plan = *a.plan;
  const int64_t C = g.channels, H = g.in_h, W = g.in_w, O = a.out_c;
  const int64_t K = g.win.taps(), P = g.pixels(), G = g.win.offset_group, cpg = C / G;
  const int64_t cg = C / g.win.group, og = O / g.win.group;
  const bool depthwise = cg == 1 && og == 1;
  const int64_t sx = plan.ox * C, sy = plan.oy * C;
  const int64_t ps = K * C;  // a pixel's samples' stride in s

  // one group: a flat product over k = t * C + ci for up to 6 pixels at a time (2 where
  // their samples would crowd the cache: the pass offers RectConv within this count only,
  // by default, the fused_max_samples setting, geometry/forms.py); few channels: their
  // samples from 4-float pixels (depthwise layers: depthwise_conv)
  const bool flat = g.win.group == 1 && !depthwise;
  const bool few = flat && C <= 4 && G == 1;
  const int64_t npb = !flat ? 2 : ps <= 1024 ? 6 : 2;
  std::unique_ptr<Scratch> scratch;
  if (depthwise) {
    const float* xd = channels_last_input(a.x, a.batch, C, H, W, g.win.channels_last, *a.par,
                                          &scratch);
    depthwise_conv(a, xd);
    return;
  }
  const float* xs = few ? padded4_input(a.x, a.batch, C, H, W, g.win.channels_last, *a.par,
                                        &scratch)
                        : channels_last_input(a.x, a.batch, C, H, W, g.win.channels_last,
                                              *a.par, &scratch);
  const int64_t px = few ? 4 : C;  // floats per input pixel in xs

  // pixel blocks: a task's output tile (block x O floats) stays within ~64 KiB
  // (a whole number of the product's pixel groups)
  int64_t block = std::max<int64_t>(8, std::min<int64_t>(256, 16384 / std::max<int64_t>(O, 1)));
  block -= block % npb;
  const int64_t blocks = (P + block - 1) / block;
  parallel_for(*a.par, size_t(a.batch * blocks), [&](size_t task) {
    const int64_t b = int64_t(task) / blocks, p0 = (int64_t(task) % blocks) * block;
    const int64_t pn = std::min(block, P - p0);
    const int64_t cam = b % plan.cameras;
    const float* xn = xs + b * H * W * px;
    AlignedFloats tile = aligned_floats(size_t(pn * O));
    aligned_vector<float> s(size_t(npb * ps + 4));  // npb pixels' samples
    // every offset group's samples of output pixel pi (channels-last rows) into dst
    auto samples = [&](int64_t pi, float* dst) {
      for (int64_t gi = 0; gi < G; ++gi) {
        const size_t e = plan.entry(cam, gi) + size_t(pi * K);
        sample_pixel(xn, C, plan.base.data() + e, plan.weight.data() + 4 * e, K, sx, sy,
                     gi * cpg, (gi + 1) * cpg, dst);
      }
    };
    if (flat) {
      const int64_t sx4 = plan.ox * 4, sy4 = plan.oy * 4;
      for (int64_t p = 0; p < pn; p += npb) {
        const int np = int(std::min(npb, pn - p));
        for (int q = 0; q < np; ++q) {
          const size_t e = plan.entry(cam, 0) + size_t((p0 + p + q) * K);
          if (few)
            sample_pixel4(xn, C, plan.base.data() + e, plan.weight.data() + 4 * e, K, sx4,
                          sy4, s.data() + q * ps);
          else
            samples(p0 + p + q, s.data() + q * ps);
        }
        float* out = tile.get() + p * O;
        switch (np) {
          case 6: mac_flat_all<6>(s.data(), K, C, ps, a.wt, O, a.bias, out); break;
          case 5: mac_flat_all<5>(s.data(), K, C, ps, a.wt, O, a.bias, out); break;
          case 4: mac_flat_all<4>(s.data(), K, C, ps, a.wt, O, a.bias, out); break;
          case 3: mac_flat_all<3>(s.data(), K, C, ps, a.wt, O, a.bias, out); break;
          case 2: mac_flat_all<2>(s.data(), K, C, ps, a.wt, O, a.bias, out); break;
          default: mac_flat_all<1>(s.data(), K, C, ps, a.wt, O, a.bias, out);
        }
      }
    } else {
      // grouped layers, two pixels at a time: every tap's samples (s), then per group
      // and block of output channels a register-held product with the weights
      // ([group][t][ci][o]), each weight vector loaded once for both pixels
      for (int64_t p = 0; p < pn; p += 2) {
        const int np = pn - p >= 2 ? 2 : 1;
        for (int q = 0; q < np; ++q) samples(p0 + p + q, s.data() + q * ps);
        float* out = tile.get() + p * O;
        for (int64_t gr = 0; gr < g.win.group; ++gr) {
          const float* wg = a.wt + gr * K * cg * og;
          const float* sg = s.data() + gr * cg;
          float* og_out = out + gr * og;
          const float* bg = a.bias + gr * og;
          for (int64_t o = 0; o < og;) {
            const int64_t r = std::min<int64_t>(4, (og - o) / VL);
            if (r == 0) {  // the output channels left over a whole vector
              mac_scalar(sg, K, C, ps, cg, wg, og, bg, o, og_out, O, np);
              break;
            }
            if (np == 2) {
              switch (r) {
                case 4: mac_vectors<4, 2>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
                case 3: mac_vectors<3, 2>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
                case 2: mac_vectors<2, 2>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
                default: mac_vectors<1, 2>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
              }
            } else {
              switch (r) {
                case 4: mac_vectors<4, 1>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
                case 3: mac_vectors<3, 1>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
                case 2: mac_vectors<2, 1>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
                default: mac_vectors<1, 1>(sg, K, C, ps, cg, wg, og, bg, o, og_out, O); break;
              }
            }
            o += r * VL;
          }
        }
      }
    }
    activate(tile.get(), pn * O, g.win);
    write_tile(tile.get(), a.y, b, p0, pn, O, P, g.win.channels_last);
  });
}

void rect_sample(const SampleArgs& a) {
  const Geometry& g = *a.geo;
  const Plan& plan = *a.plan;
  const int64_t C = g.channels, H = g.in_h, W = g.in_w;
  const int64_t K = g.win.taps(), P = g.pixels(), G = g.win.offset_group, cpg = C / G;
  const int64_t ox = plan.ox, oy = plan.oy;
  const size_t total = plan.base.size();

  if (cpg >= VL) {
    // channels-last: each tap's samples of a pixel block as channel vectors into a small
    // tile, then written out plane by plane (y[c * K + t] is contiguous over pixels)
    Scratch nhwc(size_t(a.batch * H * W * C));
    parallel_for(*a.par, size_t(a.batch * H), [&](size_t i) {
      const int64_t b = int64_t(i) / H, y = int64_t(i) % H;
      to_nhwc_row(a.x + b * C * H * W, C, H, W, y, nhwc.get() + b * H * W * C);
    });
    const int64_t block = std::max<int64_t>(8, std::min<int64_t>(64, 8192 / cpg));
    const int64_t blocks = (P + block - 1) / block;
    const int64_t sx = ox * C, sy = oy * C;
    parallel_for(*a.par, size_t(a.batch * blocks), [&](size_t task) {
      const int64_t b = int64_t(task) / blocks, p0 = (int64_t(task) % blocks) * block;
      const int64_t pn = std::min(block, P - p0);
      const int64_t cam = b % plan.cameras;
      const float* xn = nhwc.get() + b * H * W * C;
      AlignedFloats tile = aligned_floats(size_t(block * cpg));
      for (int64_t gi = 0; gi < G; ++gi) {
        const size_t e0 = plan.entry(cam, gi);
        const int64_t cb = gi * cpg;
        for (int64_t t = 0; t < K; ++t) {
          const size_t e = e0 + size_t(t * P + p0);
          const int32_t* bs = plan.base.data() + e;
          const float* w0 = plan.weight.data() + e;
          const float* w1 = w0 + total;
          const float* w2 = w1 + total;
          const float* w3 = w2 + total;
          for (int64_t p = 0; p < pn; ++p) {
            const float* r0 = xn + int64_t(bs[p]) * C + cb;
            const float* r1 = r0 + sx;
            const float* r2 = r0 + sy;
            const float* r3 = r2 + sx;
            const vf va = bcast(w0[p]), vb = bcast(w1[p]), vc = bcast(w2[p]), vd = bcast(w3[p]);
            float* dst = tile.get() + p * cpg;
            int64_t c = 0;
            for (; c + VL <= cpg; c += VL)
              store(dst + c, va * load(r0 + c) + vb * load(r1 + c) + vc * load(r2 + c) +
                                 vd * load(r3 + c));
            for (; c < cpg; ++c)
              dst[c] = w0[p] * r0[c] + w1[p] * r1[c] + w2[p] * r2[c] + w3[p] * r3[c];
          }
          transpose(tile.get(), cpg, a.y + ((b * C + cb) * K + t) * P + p0, K * P, pn, cpg);
        }
      }
    });
    return;
  }

  if (C <= 4 && G == 1) {
    // stems: pixels as 4-float vectors (channels padded with zeros), one load per corner
    typedef float v4 __attribute__((vector_size(16)));
    typedef float v4u __attribute__((vector_size(16), aligned(4), __may_alias__));
    Scratch px4(size_t(a.batch * H * W * 4));
    parallel_for(*a.par, size_t(a.batch * H), [&](size_t i) {
      const int64_t b = int64_t(i) / H, y = int64_t(i) % H;
      float* d = px4.get() + (b * H + y) * W * 4;
      for (int64_t xx = 0; xx < W; ++xx)
        for (int64_t c = 0; c < 4; ++c)
          d[xx * 4 + c] = c < C ? a.x[((b * C + c) * H + y) * W + xx] : 0.0f;
    });
    const int64_t block = 512;
    const int64_t blocks = (P + block - 1) / block;
    const int64_t sx = ox * 4, sy = oy * 4;
    parallel_for(*a.par, size_t(a.batch * blocks), [&](size_t task) {
      const int64_t b = int64_t(task) / blocks, p0 = (int64_t(task) % blocks) * block;
      const int64_t pn = std::min(block, P - p0);
      const int64_t cam = b % plan.cameras;
      const float* xn = px4.get() + b * H * W * 4;
      const size_t e0 = plan.entry(cam, 0);
      float* yb = a.y + b * C * K * P + p0;
      for (int64_t t = 0; t < K; ++t) {
        const size_t e = e0 + size_t(t * P + p0);
        const int32_t* bs = plan.base.data() + e;
        const float* w0 = plan.weight.data() + e;
        const float* w1 = w0 + total;
        const float* w2 = w1 + total;
        const float* w3 = w2 + total;
        float* y0 = yb + t * P;
        for (int64_t p = 0; p < pn; ++p) {
          const float* r0 = xn + int64_t(bs[p]) * 4;
          const v4 v = w0[p] * *reinterpret_cast<const v4u*>(r0) +
                       w1[p] * *reinterpret_cast<const v4u*>(r0 + sx) +
                       w2[p] * *reinterpret_cast<const v4u*>(r0 + sy) +
                       w3[p] * *reinterpret_cast<const v4u*>(r0 + sy + sx);
          for (int64_t c = 0; c < C; ++c) y0[c * K * P + p] = v[c];
        }
      }
    });
    return;
  }

  // few channels per offset group: planar, each plan entry read once for all its channels
  const int64_t block = 512;
  const int64_t blocks = (P + block - 1) / block;
  parallel_for(*a.par, size_t(a.batch * blocks), [&](size_t task) {
    const int64_t b = int64_t(task) / blocks, p0 = (int64_t(task) % blocks) * block;
    const int64_t pn = std::min(block, P - p0);
    const int64_t cam = b % plan.cameras;
    for (int64_t gi = 0; gi < G; ++gi) {
      const size_t e0 = plan.entry(cam, gi);
      const float* xg = a.x + (b * C + gi * cpg) * H * W;
      float* yg = a.y + (b * C + gi * cpg) * K * P + p0;
      for (int64_t t = 0; t < K; ++t) {
        const size_t e = e0 + size_t(t * P + p0);
        const int32_t* bs = plan.base.data() + e;
        const float* w0 = plan.weight.data() + e;
        const float* w1 = w0 + total;
        const float* w2 = w1 + total;
        const float* w3 = w2 + total;
        int64_t p = 0;
#if defined(__AVX2__)
        const __m256i vox = _mm256_set1_epi32(int(ox)), voy = _mm256_set1_epi32(int(oy));
        for (; p + 8 <= pn; p += 8) {
          const __m256i i0 = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(bs + p));
          const __m256i i1 = _mm256_add_epi32(i0, vox);
          const __m256i i2 = _mm256_add_epi32(i0, voy);
          const __m256i i3 = _mm256_add_epi32(i2, vox);
          const __m256 a0 = _mm256_loadu_ps(w0 + p), a1 = _mm256_loadu_ps(w1 + p),
                       a2 = _mm256_loadu_ps(w2 + p), a3 = _mm256_loadu_ps(w3 + p);
          for (int64_t c = 0; c < cpg; ++c) {
            const float* xc = xg + c * H * W;
            __m256 v = _mm256_mul_ps(a0, _mm256_i32gather_ps(xc, i0, 4));
            v = _mm256_fmadd_ps(a1, _mm256_i32gather_ps(xc, i1, 4), v);
            v = _mm256_fmadd_ps(a2, _mm256_i32gather_ps(xc, i2, 4), v);
            v = _mm256_fmadd_ps(a3, _mm256_i32gather_ps(xc, i3, 4), v);
            _mm256_storeu_ps(yg + (c * K + t) * P + p, v);
          }
        }
#endif
        for (; p < pn; ++p) {
          for (int64_t c = 0; c < cpg; ++c) {
            const float* r = xg + c * H * W + bs[p];
            yg[(c * K + t) * P + p] =
                w0[p] * r[0] + w1[p] * r[ox] + w2[p] * r[oy] + w3[p] * r[oy + ox];
          }
        }
      }
    }
  });
}

void rect_sum(const SumArgs& a) {
  const Geometry& g = *a.geo;
  const Plan& plan = *a.plan;
  const int64_t C = g.channels, H = g.in_h, W = g.in_w, O = a.out_c;
  const int64_t K = g.win.taps(), P = g.pixels();
  const int64_t sx = plan.ox * C, sy = plan.oy * C;

  std::unique_ptr<Scratch> scratch;
  const float* xs = channels_last_input(a.x, a.batch, C, H, W, g.win.channels_last, *a.par,
                                        &scratch);
  const int64_t block = std::max<int64_t>(8, std::min<int64_t>(256, 16384 / std::max<int64_t>(O, 1)));
  const int64_t blocks = (P + block - 1) / block;
  parallel_for(*a.par, size_t(a.batch * blocks), [&](size_t task) {
    const int64_t b = int64_t(task) / blocks, p0 = (int64_t(task) % blocks) * block;
    const int64_t pn = std::min(block, P - p0);
    const int64_t cam = b % plan.cameras;
    const float* xn = xs + b * H * W * C;
    AlignedFloats tile = aligned_floats(size_t(pn * O));
    const size_t e0 = plan.entry(cam, 0) + size_t(p0 * K);
    for (int64_t c = 0; c < O;) {
      const int64_t r = std::min<int64_t>(4, (O - c) / VL);
      for (int64_t p = 0; p < pn; ++p) {
        const size_t e = e0 + size_t(p * K);
        const int32_t* base = plan.base.data() + e;
        const float* w4 = plan.weight.data() + 4 * e;
        float* out = tile.get() + p * O;
        if (r == 0) {  // the channels left over a whole vector
          for (int64_t k = c; k < O; ++k) {
            float acc = a.bias[k];
            for (int64_t t = 0; t < K; ++t) {
              const float* r0 = xn + int64_t(base[t]) * C + t * O + k;
              acc += w4[4 * t] * r0[0] + w4[4 * t + 1] * r0[sx] + w4[4 * t + 2] * r0[sy] +
                     w4[4 * t + 3] * r0[sy + sx];
            }
            out[k] = acc;
          }
          continue;
        }
        switch (r) {  // a constant vector count: the accumulators stay in registers
          case 4: sum_vectors<4>(xn, C, base, w4, K, sx, sy, O, a.bias, c, out); break;
          case 3: sum_vectors<3>(xn, C, base, w4, K, sx, sy, O, a.bias, c, out); break;
          case 2: sum_vectors<2>(xn, C, base, w4, K, sx, sy, O, a.bias, c, out); break;
          default: sum_vectors<1>(xn, C, base, w4, K, sx, sy, O, a.bias, c, out); break;
        }
      }
      c = r ? c + r * VL : O;
    }
    write_tile(tile.get(), a.y, b, p0, pn, O, P, g.win.channels_last);
  });
}

void rect_gather(const GatherArgs& a) {
  const int64_t C = a.channels, L = a.length, F = a.fan, M = a.outputs;
  if (C >= VL) {
    // channels-last: each output location's gathered rows as channel vectors into a small
    // tile, written out plane by plane (y[c] is contiguous over locations)
    Scratch nhwc(size_t(a.batch * L * C));
    const int64_t rows = (L + 255) / 256;  // the copy in row-like pieces of 256 values
    parallel_for(*a.par, size_t(a.batch * rows), [&](size_t i) {
      const int64_t b = int64_t(i) / rows, r0 = (int64_t(i) % rows) * 256;
      transpose(a.x + b * C * L + r0, L, nhwc.get() + (b * L + r0) * C, C, C,
                std::min<int64_t>(256, L - r0));
    });
    const int64_t block = std::max<int64_t>(8, std::min<int64_t>(256, 16384 / C));
    const int64_t blocks = (M + block - 1) / block;
    parallel_for(*a.par, size_t(a.batch * blocks), [&](size_t task) {
      const int64_t b = int64_t(task) / blocks, m0 = (int64_t(task) % blocks) * block;
      const int64_t mn = std::min(block, M - m0);
      const float* xn = nhwc.get() + b * L * C;
      AlignedFloats tile = aligned_floats(size_t(mn * C));
      for (int64_t c = 0; c < C;) {
        const int64_t r = std::min<int64_t>(4, (C - c) / VL);
        for (int64_t m = 0; m < mn; ++m) {
          const int32_t* ix = a.index + (m0 + m) * F;
          const float* wt = a.weight + (m0 + m) * F;
          float* out = tile.get() + m * C;
          if (r == 0) {  // the channels left over a whole vector
            for (int64_t k = c; k < C; ++k) {
              float acc = 0.0f;
              for (int64_t f = 0; f < F; ++f) acc += wt[f] * xn[int64_t(ix[f]) * C + k];
              out[k] = acc;
            }
            continue;
          }
          switch (r) {  // a constant vector count: the accumulators stay in registers
            case 4: gather_vectors<4>(xn, C, ix, wt, F, c, out); break;
            case 3: gather_vectors<3>(xn, C, ix, wt, F, c, out); break;
            case 2: gather_vectors<2>(xn, C, ix, wt, F, c, out); break;
            default: gather_vectors<1>(xn, C, ix, wt, F, c, out); break;
          }
        }
        c = r ? c + r * VL : C;
      }
      transpose(tile.get(), C, a.y + b * C * M + m0, M, mn, C);
    });
    return;
  }
  // few channels: planar, each table entry read once per channel
  const int64_t block = 1024;
  const int64_t blocks = (M + block - 1) / block;
  parallel_for(*a.par, size_t(a.batch * blocks), [&](size_t task) {
    const int64_t b = int64_t(task) / blocks, m0 = (int64_t(task) % blocks) * block;
    const int64_t m1 = std::min(M, m0 + block);
    for (int64_t c = 0; c < C; ++c) {
      const float* xc = a.x + (b * C + c) * L;
      float* yc = a.y + (b * C + c) * M;
      for (int64_t m = m0; m < m1; ++m) {
        const int32_t* ix = a.index + m * F;
        const float* wt = a.weight + m * F;
        float acc = 0.0f;
        for (int64_t f = 0; f < F; ++f) acc += wt[f] * xc[ix[f]];
        yc[m] = acc;
      }
    }
  });
}

}  // namespace RECTONNX_ISA_NS
}  // namespace rectonnx
