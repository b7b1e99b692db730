// F(4x4, 3x3) Winograd convolution kernels for CPUs with AVX-512, for `src/models/winograd.rs`: the
// forward pass of a 3x3 stride-1 convolution of a padded input (no padding of its own) and its kernels'
// gradient, as three transforms and one product over channels per transformed position (Lavin & Gray,
// "Fast Algorithms for Convolutional Neural Networks", CVPR 2016), the same algorithm and interpolation
// points (0, 1, -1, 2, -2, infinity) as `winograd::tiles_4x4_with` / `weight_grad_4x4` in libtorch
// operations. What those leave on the table on an AVX-512 AMD EPYC: libtorch's matrix products run at
// about a third of oneDNN's direct convolution's rate there (MKL's code path for the CPU), and the
// gathers and permutes between them copy every buffer once more. Here each transform is one pass over
// its tensor, and the 36 products are a register-blocked AVX-512 kernel reading the transforms where
// they lie.
//
// Layouts (P tiles: p = (n th + ty) tw + tx, th = H / 4, tw = W / 4; Pp = P rounded up to 32, the
// extra tiles zero):
// - V = B^T d B of each 6x6 input tile (stride 4): [36, C, Pp], tiles contiguous.
// - U = G g G^T of each kernel: [36, Co, Ci] (`winograd::kernels_4x4`).
// - M = U V over channels: [36, Co, Pp]; y = A^T m A + bias: [N, Co, H, W].
// - The kernels' gradient: A dy A^T of each 4x4 block of the output's gradient ([36, Pp, Co]),
//   dU^T = V dM^T over the tiles ([36, Ci, Co]) and G^T dU G back to the 3x3 taps.
// The transforms' buffers are per-thread scratch memory mapped outside the heap (`scratch`); what
// libtorch's allocator sees is the outputs alone, as for its own convolution.
//
// Tensors cross as tch's handles; failures return -1 with a malloc'd message, as in `autograd.cpp`.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <immintrin.h>
#include <sys/mman.h>

#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <stdexcept>
#include <string>
#include <algorithm>
#include <vector>

typedef at::Tensor *tensor;

// In src/autograd.cpp: a malloc'd copy of an exception's message for an FFI call's *error.
char *xs_copy_message(const char *m);

namespace {

// The kernels' gradient takes its products with Co as the columns of the 6 x 64 register blocks read
// 32 at a time: Co must be a multiple of this (xs_wino4_grad_fits; elsewhere the operations form).
constexpr int64_t kGradColumns = 32;

int64_t round32(int64_t p) { return (p + 31) / 32 * 32; }

void check_input(const at::Tensor &t, const char *what) {
  if (t.device().type() != at::kCPU || t.scalar_type() != at::kFloat || t.dim() != 4)
    throw std::invalid_argument(std::string(what) + ": a 4-D float CPU tensor expected");
}

// C[i][j] = sum_k A(i, k) B(k, j) for a block of R rows and 16 NV columns: A(i, k) at a[i lda_i + k
// lda_k] (each a broadcast, so any strides), B's rows of 16 NV contiguous floats ldb apart, C's ldc apart.
template <int R, int NV>
__attribute__((target("avx512f"))) inline void block(int64_t K, const float *a, int64_t lda_i, int64_t lda_k,
                                                       const float *b, int64_t ldb, float *c, int64_t ldc) {
  __m512 acc[R][NV];
#pragma GCC unroll 8
  for (int r = 0; r < R; r++)
#pragma GCC unroll 4
    for (int v = 0; v < NV; v++) acc[r][v] = _mm512_setzero_ps();
  for (int64_t k = 0; k < K; k++) {
    __m512 bv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; v++) bv[v] = _mm512_loadu_ps(b + k * ldb + 16 * v);
    const float *ak = a + k * lda_k;
#pragma GCC unroll 8
    for (int r = 0; r < R; r++) {
      __m512 x = _mm512_set1_ps(ak[r * lda_i]);
#pragma GCC unroll 4
      for (int v = 0; v < NV; v++) acc[r][v] = _mm512_fmadd_ps(x, bv[v], acc[r][v]);
    }
  }
#pragma GCC unroll 8
  for (int r = 0; r < R; r++)
#pragma GCC unroll 4
    for (int v = 0; v < NV; v++) _mm512_storeu_ps(c + r * ldc + 16 * v, acc[r][v]);
}

// The rows i0.. of C [M, N] = A B for the column block at j of 16 NV columns: 6 rows at a time (24
// accumulators where NV = 4, of AVX-512's 32 registers), the rest one by one.
template <int NV>
__attribute__((target("avx512f"))) void rows(int64_t M, int64_t K, const float *a, int64_t lda_i, int64_t lda_k,
                                             const float *b, int64_t ldb, float *c, int64_t ldc) {
  int64_t i = 0;
  for (; i + 6 <= M; i += 6) block<6, NV>(K, a + i * lda_i, lda_i, lda_k, b, ldb, c + i * ldc, ldc);
  for (; i < M; i++) block<1, NV>(K, a + i * lda_i, lda_i, lda_k, b, ldb, c + i * ldc, ldc);
}

// C [M, N] = A B with A(i, k) as in `block` and B [K, N] (row stride ldb), N a multiple of 32: column
// panels of B (K x 64, reused by every row block) outermost, a last one of 32 columns where N needs it.
__attribute__((target("avx512f"))) void gemm(int64_t M, int64_t N, int64_t K, const float *a, int64_t lda_i,
                                             int64_t lda_k, const float *b, int64_t ldb, float *c, int64_t ldc) {
  int64_t j = 0;
  for (; j + 64 <= N; j += 64) rows<4>(M, K, a, lda_i, lda_k, b + j, ldb, c + j, ldc);
  if (j < N) rows<2>(M, K, a, lda_i, lda_k, b + j, ldb, c + j, ldc);
}

// B^T of F(4, 3) applied to 6 vectors: o = B^T d.
__attribute__((target("avx512f"))) inline void bt6(const __m512 d[6], __m512 o[6]) {
  const __m512 f2 = _mm512_set1_ps(2.0f), f4 = _mm512_set1_ps(4.0f), f5 = _mm512_set1_ps(5.0f);
  __m512 s43 = _mm512_add_ps(d[4], d[3]), d43 = _mm512_sub_ps(d[4], d[3]);
  __m512 s43b = _mm512_sub_ps(d[4], d[2]), d13 = _mm512_sub_ps(d[1], d[3]);
  o[0] = _mm512_add_ps(_mm512_fnmadd_ps(f5, d[2], _mm512_mul_ps(f4, d[0])), d[4]);
  o[1] = _mm512_fnmadd_ps(f4, _mm512_add_ps(d[1], d[2]), s43);
  o[2] = _mm512_fmadd_ps(f4, _mm512_sub_ps(d[1], d[2]), d43);
  o[3] = _mm512_fnmadd_ps(f2, d13, s43b);
  o[4] = _mm512_fmadd_ps(f2, d13, s43b);
  o[5] = _mm512_add_ps(_mm512_fnmadd_ps(f5, d[3], _mm512_mul_ps(f4, d[1])), d[5]);
}

// A^T of F(4, 3) applied to 6 vectors: o = A^T m (4 entries).
__attribute__((target("avx512f"))) inline void at6(const __m512 m[6], __m512 o[4]) {
  const __m512 f2 = _mm512_set1_ps(2.0f), f4 = _mm512_set1_ps(4.0f), f8 = _mm512_set1_ps(8.0f);
  __m512 s12 = _mm512_add_ps(m[1], m[2]), d12 = _mm512_sub_ps(m[1], m[2]);
  __m512 s34 = _mm512_add_ps(m[3], m[4]), d34 = _mm512_sub_ps(m[3], m[4]);
  o[0] = _mm512_add_ps(_mm512_add_ps(m[0], s12), s34);
  o[1] = _mm512_fmadd_ps(f2, d34, d12);
  o[2] = _mm512_fmadd_ps(f4, s34, s12);
  o[3] = _mm512_add_ps(_mm512_fmadd_ps(f8, d34, d12), m[5]);
}

// A of F(4, 3) applied to 4 vectors: o = A v (6 entries), the adjoint of `at6`.
__attribute__((target("avx512f"))) inline void a4(const __m512 v[4], __m512 o[6]) {
  const __m512 f2 = _mm512_set1_ps(2.0f), f4 = _mm512_set1_ps(4.0f), f8 = _mm512_set1_ps(8.0f);
  __m512 s02 = _mm512_add_ps(v[0], v[2]), s13 = _mm512_add_ps(v[1], v[3]);
  __m512 f02 = _mm512_fmadd_ps(f4, v[2], v[0]), f13 = _mm512_fmadd_ps(f8, v[3], _mm512_mul_ps(f2, v[1]));
  o[0] = v[0];
  o[1] = _mm512_add_ps(s02, s13);
  o[2] = _mm512_sub_ps(s02, s13);
  o[3] = _mm512_add_ps(f02, f13);
  o[4] = _mm512_sub_ps(f02, f13);
  o[5] = v[3];
}

// The mask of the first min(16, left) lanes.
inline __mmask16 lanes(int64_t left) { return left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1); }

// Row-vector buffers: rows of `width` floats rounded up to 16, plus 16 so that gathers at 4 t + j stay in.
inline int64_t padded(int64_t width) { return (width + 15) / 16 * 16 + 16; }

// Channels c0..c1 of `input_transform`: for each row of tiles, B^T down the 6 rows (whole rows at a
// time), then B^T along each tile's 6 columns (lanes: 16 tiles, gathered at stride 4).
__attribute__((target("avx512f"))) void input_channels(const float *xp, int64_t n, int64_t c, int64_t th,
                                                       int64_t tw, float *v, int64_t c0, int64_t c1) {
  const int64_t hp = 4 * th + 2, wp = 4 * tw + 2, p_all = n * th * tw, pp = round32(p_all), ew = padded(wp);
  std::vector<float> buf(6 * ew, 0.0f);
  float *e = buf.data();
  const __m512i idx = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                                         _mm512_set1_epi32(4));
  for (int64_t ch = c0; ch < c1; ch++) {
    for (int64_t b = 0; b < n; b++) {
      const float *plane = xp + (b * c + ch) * hp * wp;
      for (int64_t ty = 0; ty < th; ty++) {
        const float *row = plane + 4 * ty * wp;
        for (int64_t x = 0; x < wp; x += 16) {
          __mmask16 m = lanes(wp - x);
          __m512 d[6], o[6];
          for (int r = 0; r < 6; r++) d[r] = _mm512_maskz_loadu_ps(m, row + r * wp + x);
          bt6(d, o);
          for (int i = 0; i < 6; i++) _mm512_storeu_ps(e + i * ew + x, o[i]);
        }
        const int64_t p0 = (b * th + ty) * tw;
        for (int64_t t = 0; t < tw; t += 16) {
          __mmask16 m = lanes(tw - t);
          for (int i = 0; i < 6; i++) {
            __m512 d[6], o[6];
            for (int j = 0; j < 6; j++)
              d[j] = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, idx, e + i * ew + 4 * t + j, 4);
            bt6(d, o);
            for (int j = 0; j < 6; j++) _mm512_mask_storeu_ps(v + ((i * 6 + j) * c + ch) * pp + p0 + t, m, o[j]);
          }
        }
      }
    }
    for (int k = 0; k < 36; k++) std::fill(v + (k * c + ch) * pp + p_all, v + (k * c + ch) * pp + pp, 0.0f);
  }
}

void input_transform(const float *xp, int64_t n, int64_t c, int64_t th, int64_t tw, float *v) {
  at::parallel_for(0, c, 1, [&](int64_t c0, int64_t c1) { input_channels(xp, n, c, th, tw, v, c0, c1); });
}

// Channels c0..c1 of `output_transform`: for each row of tiles, A^T along each tile's 6 columns (lanes:
// 16 tiles), A^T down its 6 rows, and the 4 x 4 outputs of the 16 tiles written as 4 rows of 64.
__attribute__((target("avx512f"))) void output_channels(const float *m, const float *bias, int64_t n, int64_t co,
                                                        int64_t th, int64_t tw, float *y, int64_t c0, int64_t c1) {
  const int64_t h = 4 * th, w = 4 * tw, pp = round32(n * th * tw);
  alignas(64) float out[4][64];
  for (int64_t ch = c0; ch < c1; ch++) {
    const __m512 bv = _mm512_set1_ps(bias == nullptr ? 0.0f : bias[ch]);
    for (int64_t b = 0; b < n; b++) {
      float *plane = y + (b * co + ch) * h * w;
      for (int64_t ty = 0; ty < th; ty++) {
        const int64_t p0 = (b * th + ty) * tw;
        for (int64_t t = 0; t < tw; t += 16) {
          const int64_t nt = std::min<int64_t>(16, tw - t);
          __mmask16 mk = lanes(tw - t);
          __m512 e[6][4];
          for (int i = 0; i < 6; i++) {
            __m512 d[6];
            for (int j = 0; j < 6; j++) d[j] = _mm512_maskz_loadu_ps(mk, m + ((i * 6 + j) * co + ch) * pp + p0 + t);
            at6(d, e[i]);
          }
          for (int j = 0; j < 4; j++) {
            __m512 d[6], o[4];
            for (int i = 0; i < 6; i++) d[i] = e[i][j];
            at6(d, o);
            for (int i = 0; i < 4; i++) {
              alignas(64) float lane[16];
              _mm512_store_ps(lane, _mm512_add_ps(o[i], bv));
              for (int64_t q = 0; q < nt; q++) out[i][4 * q + j] = lane[q];
            }
          }
          for (int i = 0; i < 4; i++) std::memcpy(plane + (4 * ty + i) * w + 4 * t, out[i], 4 * nt * sizeof(float));
        }
      }
    }
  }
}

void output_transform(const float *m, const float *bias, int64_t n, int64_t co, int64_t th, int64_t tw, float *y) {
  at::parallel_for(0, co, 1, [&](int64_t c0, int64_t c1) { output_channels(m, bias, n, co, th, tw, y, c0, c1); });
}

// Channels c0..c1 of `grad_transform`: for each row of 4 x 4 blocks, A down the 4 rows (whole rows),
// then A along each block's 4 columns (lanes: 16 blocks, gathered at stride 4).
__attribute__((target("avx512f"))) void grad_channels(const float *g, int64_t n, int64_t co, int64_t th, int64_t tw,
                                                      float *dm, int64_t c0, int64_t c1) {
  const int64_t h = 4 * th, w = 4 * tw, p_all = n * th * tw, pp = round32(p_all), ew = padded(w);
  std::vector<float> buf(6 * ew, 0.0f);
  float *e = buf.data();
  const __m512i idx = _mm512_mullo_epi32(_mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                                         _mm512_set1_epi32(4));
  for (int64_t ch = c0; ch < c1; ch++) {
    for (int64_t b = 0; b < n; b++) {
      const float *plane = g + (b * co + ch) * h * w;
      for (int64_t ty = 0; ty < th; ty++) {
        const float *row = plane + 4 * ty * w;
        for (int64_t x = 0; x < w; x += 16) {
          __mmask16 m = lanes(w - x);
          __m512 d[4], o[6];
          for (int r = 0; r < 4; r++) d[r] = _mm512_maskz_loadu_ps(m, row + r * w + x);
          a4(d, o);
          for (int k = 0; k < 6; k++) _mm512_storeu_ps(e + k * ew + x, o[k]);
        }
        const int64_t p0 = (b * th + ty) * tw;
        for (int64_t t = 0; t < tw; t += 16) {
          __mmask16 m = lanes(tw - t);
          for (int k = 0; k < 6; k++) {
            __m512 d[4], o[6];
            for (int j = 0; j < 4; j++)
              d[j] = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, idx, e + k * ew + 4 * t + j, 4);
            a4(d, o);
            for (int l = 0; l < 6; l++) _mm512_mask_storeu_ps(dm + ((k * 6 + l) * co + ch) * pp + p0 + t, m, o[l]);
          }
        }
      }
    }
    for (int k = 0; k < 36; k++) std::fill(dm + (k * co + ch) * pp + p_all, dm + (k * co + ch) * pp + pp, 0.0f);
  }
}

void grad_transform(const float *g, int64_t n, int64_t co, int64_t th, int64_t tw, float *dm) {
  at::parallel_for(0, co, 1, [&](int64_t c0, int64_t c1) { grad_channels(g, n, co, th, tw, dm, c0, c1); });
}

// G of F(4, 3) applied to 3 vectors: o = G g (6 entries).
__attribute__((target("avx512f"))) inline void g3(const __m512 g[3], __m512 o[6]) {
  const __m512 q4 = _mm512_set1_ps(1.0f / 4.0f), q6 = _mm512_set1_ps(1.0f / 6.0f);
  const __m512 q12 = _mm512_set1_ps(1.0f / 12.0f), q24 = _mm512_set1_ps(1.0f / 24.0f);
  __m512 s02 = _mm512_add_ps(g[0], g[2]);
  __m512 e = _mm512_fmadd_ps(q24, g[0], _mm512_mul_ps(q6, g[2])), f = _mm512_mul_ps(q12, g[1]);
  o[0] = _mm512_mul_ps(q4, g[0]);
  o[1] = _mm512_mul_ps(_mm512_set1_ps(-1.0f / 6.0f), _mm512_add_ps(s02, g[1]));
  o[2] = _mm512_mul_ps(_mm512_set1_ps(-1.0f / 6.0f), _mm512_sub_ps(s02, g[1]));
  o[3] = _mm512_add_ps(e, f);
  o[4] = _mm512_sub_ps(e, f);
  o[5] = g[2];
}

// Rows r0..r1 of `kernel_transform`: lanes are 16 columns q, each kernel's 9 taps gathered.
__attribute__((target("avx512f"))) void kernel_rows(const float *w, int64_t co, int64_t ci, bool flip, float *u,
                                                    int64_t r0, int64_t r1) {
  const int64_t rows = flip ? ci : co, cols = flip ? co : ci;
  // The kernel of row r, column q: w[co][ci] with (co, ci) = (r, q), or (q, r) turned by 180 degrees.
  const int64_t row_step = flip ? 9 : ci * 9, col_step = flip ? ci * 9 : 9;
  const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
  for (int64_t r = r0; r < r1; r++) {
    for (int64_t q = 0; q < cols; q += 16) {
      __mmask16 m = lanes(cols - q);
      const float *base = w + r * row_step + q * col_step;
      const __m512i idx = _mm512_mullo_epi32(lane, _mm512_set1_epi32((int)col_step));
      __m512 t[3][3], e[6][3];
      for (int a = 0; a < 3; a++)
        for (int b = 0; b < 3; b++) {
          int tap = flip ? 3 * (2 - a) + (2 - b) : 3 * a + b;
          t[a][b] = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), m, idx, base + tap, 4);
        }
      // Down the taps' rows, then along each row: U = G g G^T.
      for (int b = 0; b < 3; b++) {
        __m512 col[3] = {t[0][b], t[1][b], t[2][b]}, o[6];
        g3(col, o);
        for (int i = 0; i < 6; i++) e[i][b] = o[i];
      }
      for (int i = 0; i < 6; i++) {
        __m512 o[6];
        g3(e[i], o);
        for (int j = 0; j < 6; j++) _mm512_mask_storeu_ps(u + ((i * 6 + j) * rows + r) * cols + q, m, o[j]);
      }
    }
  }
}

// The calling thread's scratch buffer `slot` (0-3) of at least `count` floats, mapped from the system
// outside the heap. The transforms' buffers (2.25x a convolution's input or output each, and the
// kernels' transforms) live here rather than in libtorch's allocator: taken and given back a few
// hundred times an iteration between the activations autograd keeps, they fragmented glibc's heap
// and raised the training step's peak by 150-300 MB at 256x192 (measured); held, they cost their
// largest size once (about 40 MB at 256x192, 100 MB at 512x384).
struct Scratch {
  float *data = nullptr;
  size_t bytes = 0;
  ~Scratch() {
    if (data != nullptr) munmap(data, bytes);
  }
};

float *scratch(int slot, int64_t count) {
  thread_local Scratch buffers[4];
  auto &b = buffers[slot];
  size_t bytes = (size_t)count * sizeof(float);
  if (b.bytes < bytes) {
    if (b.data != nullptr) munmap(b.data, b.bytes);
    void *p = mmap(nullptr, bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (p == MAP_FAILED) {
      b = Scratch();
      throw std::runtime_error("F(4x4): out of memory for a scratch buffer");
    }
    b.data = static_cast<float *>(p);
    b.bytes = bytes;
  }
  return b.data;
}

// U [36, rows, cols] of the kernels w [Co, Ci, 3, 3] (`xs_wino4_kernels`) into u.
void kernel_transform(const at::Tensor &w, bool flip, float *u) {
  int64_t co = w.size(0), ci = w.size(1), rows = flip ? ci : co;
  const float *pw = w.data_ptr<float>();
  at::parallel_for(0, rows, 1, [&](int64_t r0, int64_t r1) { kernel_rows(pw, co, ci, flip, u, r0, r1); });
}

void check_kernels(const at::Tensor &w) {
  check_input(w, "F(4x4) kernels");
  if (w.size(2) != 3 || w.size(3) != 3 || w.size(1) * 9 > (int64_t)1 << 26)
    throw std::invalid_argument("F(4x4) kernels: [Co, Ci, 3, 3] expected");
}

// G^T of F(4, 3) applied to 6 vectors: o = G^T m (3 entries), the adjoint of `g3`.
__attribute__((target("avx512f"))) inline void gt6(const __m512 m[6], __m512 o[3]) {
  const __m512 q4 = _mm512_set1_ps(1.0f / 4.0f), q6 = _mm512_set1_ps(1.0f / 6.0f);
  const __m512 q12 = _mm512_set1_ps(1.0f / 12.0f), q24 = _mm512_set1_ps(1.0f / 24.0f);
  __m512 s12 = _mm512_add_ps(m[1], m[2]), d21 = _mm512_sub_ps(m[2], m[1]);
  __m512 s34 = _mm512_add_ps(m[3], m[4]), d34 = _mm512_sub_ps(m[3], m[4]);
  o[0] = _mm512_fmadd_ps(q24, s34, _mm512_fnmadd_ps(q6, s12, _mm512_mul_ps(q4, m[0])));
  o[1] = _mm512_fmadd_ps(q12, d34, _mm512_mul_ps(q6, d21));
  o[2] = _mm512_add_ps(_mm512_mul_ps(q6, _mm512_sub_ps(s34, s12)), m[5]);
}

// Rows (input channels) c0..c1 of the kernels' gradient dw [Co, Ci, 3, 3] = G^T dU G from dU^T
// [36, Ci, Co] (lanes: 16 output channels).
__attribute__((target("avx512f"))) void kernel_grad_rows(const float *dut, int64_t ci, int64_t co, float *dw,
                                                         int64_t c0, int64_t c1) {
  for (int64_t c = c0; c < c1; c++) {
    for (int64_t q = 0; q < co; q += 16) {
      __mmask16 mk = lanes(co - q);
      __m512 r[6][3];
      for (int i = 0; i < 6; i++) {
        __m512 m[6];
        for (int j = 0; j < 6; j++) m[j] = _mm512_maskz_loadu_ps(mk, dut + ((i * 6 + j) * ci + c) * co + q);
        gt6(m, r[i]);
      }
      for (int b = 0; b < 3; b++) {
        __m512 m[6] = {r[0][b], r[1][b], r[2][b], r[3][b], r[4][b], r[5][b]}, o[3];
        gt6(m, o);
        for (int a = 0; a < 3; a++) {
          alignas(64) float lane[16];
          _mm512_store_ps(lane, o[a]);
          for (int64_t l = 0; l < std::min<int64_t>(16, co - q); l++) dw[((q + l) * ci + c) * 9 + 3 * a + b] = lane[l];
        }
      }
    }
  }
}

float *input_tiles(const at::Tensor &xp, int64_t th, int64_t tw, int slot);

// The convolution of xp by F(4x4) with transformed kernels pu [36, Co, Ci] and an optional bias.
at::Tensor conv_with(const at::Tensor &xp_, const float *pu, int64_t co, tensor bias_) {
  check_input(xp_, "F(4x4) input");
  auto xp = xp_.contiguous();
  int64_t n = xp.size(0), ci = xp.size(1), th = (xp.size(2) - 2) / 4, tw = (xp.size(3) - 2) / 4;
  if ((xp.size(2) - 2) % 4 != 0 || (xp.size(3) - 2) % 4 != 0 || th < 1 || tw < 1)
    throw std::invalid_argument("F(4x4) input: output sides must be positive multiples of 4");
  int64_t pp = round32(n * th * tw);
  const float *pv = input_tiles(xp, th, tw, 0);
  float *pm = scratch(1, 36 * co * pp);
  at::parallel_for(0, 36, 1, [&](int64_t k0, int64_t k1) {
    for (int64_t k = k0; k < k1; k++)
      gemm(co, pp, ci, pu + k * co * ci, ci, 1, pv + k * ci * pp, pp, pm + k * co * pp, pp);
  });
  at::Tensor bias;
  if (bias_ != nullptr) bias = bias_->contiguous();
  auto y = at::empty({n, co, 4 * th, 4 * tw}, xp.options());
  output_transform(pm, bias.defined() ? bias.data_ptr<float>() : nullptr, n, co, th, tw, y.data_ptr<float>());
  return y;
}

// V of xp in scratch buffer `slot`.
float *input_tiles(const at::Tensor &xp, int64_t th, int64_t tw, int slot) {
  int64_t n = xp.size(0), c = xp.size(1);
  float *v = scratch(slot, 36 * c * round32(n * th * tw));
  input_transform(xp.data_ptr<float>(), n, c, th, tw, v);
  return v;
}

}  // namespace

extern "C" {

// Whether this CPU runs the kernels (AVX-512 F).
int xs_wino4_available() { return __builtin_cpu_supports("avx512f") ? 1 : 0; }

// Whether xs_wino4_kernel_grad takes a gradient with `co` output channels.
int xs_wino4_grad_fits(int64_t co) { return co > 0 && co % kGradColumns == 0 ? 1 : 0; }

// U [36, Co, Ci] = G g G^T of the kernels w [Co, Ci, 3, 3]; with `flip`, of the kernels turned by 180
// degrees and transposed ([36, Ci, Co]: the correlation that gives a convolution's input gradient).
int xs_wino4_kernels(tensor w_, int flip, tensor *out, char **error) {
  try {
    check_kernels(*w_);
    auto w = w_->contiguous();
    int64_t co = w.size(0), ci = w.size(1), rows = flip ? ci : co, cols = flip ? co : ci;
    auto u = at::empty({36, rows, cols}, w.options());
    kernel_transform(w, flip != 0, u.data_ptr<float>());
    *out = new at::Tensor(u);
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}

// y = the 3x3 convolution of the padded input xp [N, Ci, H + 2, W + 2] (H, W multiples of 4) by
// F(4x4) with the transformed kernels u [36 Co, Ci, 1, 1] or [36, Co, Ci] and an optional bias [Co].
int xs_wino4_conv(tensor xp_, tensor u_, tensor bias_, tensor *out, char **error) {
  try {
    auto u = u_->contiguous();
    int64_t ci = xp_->dim() == 4 ? xp_->size(1) : 1;
    if (u.scalar_type() != at::kFloat || u.numel() % (36 * ci) != 0)
      throw std::invalid_argument("F(4x4) kernels: float [36 Co, Ci] expected");
    *out = new at::Tensor(conv_with(*xp_, u.data_ptr<float>(), u.numel() / (36 * ci), bias_));
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}

// `xs_wino4_conv` with the kernels w [Co, Ci, 3, 3] (with `flip`, turned by 180 degrees and transposed,
// as `xs_wino4_kernels`) transformed into scratch memory: the form for passes that use them once.
int xs_wino4_conv_kernels(tensor xp_, tensor w_, int flip, tensor bias_, tensor *out, char **error) {
  try {
    check_kernels(*w_);
    auto w = w_->contiguous();
    int64_t rows = flip ? w.size(1) : w.size(0), cols = flip ? w.size(0) : w.size(1);
    if (xp_->dim() != 4 || xp_->size(1) != cols) throw std::invalid_argument("F(4x4): the kernels' channels differ from the input's");
    float *pu = scratch(3, 36 * rows * cols);
    kernel_transform(w, flip != 0, pu);
    *out = new at::Tensor(conv_with(*xp_, pu, rows, bias_));
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}

// dw [Co, Ci, 3, 3]: the kernels' gradient of the convolution of xp [N, Ci, H + 2, W + 2] given its
// output's gradient g [N, Co, H, W] (Co a multiple of 32), by F(4x4): dU^T = V dM^T over the tiles, then
// G^T dU G.
int xs_wino4_kernel_grad(tensor g_, tensor xp_, tensor *out, char **error) {
  try {
    check_input(*xp_, "F(4x4) input");
    check_input(*g_, "F(4x4) output gradient");
    auto xp = xp_->contiguous(), g = g_->contiguous();
    int64_t n = xp.size(0), ci = xp.size(1), co = g.size(1), th = g.size(2) / 4, tw = g.size(3) / 4;
    if (g.size(2) % 4 != 0 || g.size(3) % 4 != 0 || xp.size(2) != g.size(2) + 2 || xp.size(3) != g.size(3) + 2 ||
        g.size(0) != n || co % kGradColumns != 0)
      throw std::invalid_argument("F(4x4) kernel gradient: mismatched shapes");
    int64_t pp = round32(n * th * tw);
    float *pdm = scratch(1, 36 * co * pp), *pd = scratch(2, 36 * pp * co);
    grad_transform(g.data_ptr<float>(), n, co, th, tw, pdm);
    auto opts = g.options();
    at::from_blob(pd, {36, pp, co}, opts).copy_(at::from_blob(pdm, {36, co, pp}, opts).transpose(1, 2));
    const float *pv = input_tiles(xp, th, tw, 0);
    float *pu = scratch(3, 36 * ci * co);
    at::parallel_for(0, 36, 1, [&](int64_t k0, int64_t k1) {
      for (int64_t k = k0; k < k1; k++)
        gemm(ci, co, pp, pv + k * ci * pp, pp, 1, pd + k * pp * co, co, pu + k * ci * co, co);
    });
    auto dw = at::empty({co, ci, 3, 3}, g.options());
    float *pw = dw.data_ptr<float>();
    at::parallel_for(0, ci, 1, [&](int64_t c0, int64_t c1) { kernel_grad_rows(pu, ci, co, pw, c0, c1); });
    *out = new at::Tensor(dw);
    return 0;
  } catch (const std::exception &e) {
    *error = xs_copy_message(e.what());
    return -1;
  }
}
}
