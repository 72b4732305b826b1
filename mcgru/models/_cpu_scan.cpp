// The MC-GRU recurrence (paper eq. 2, 3, 5, 6) on a CPU: the whole time loop, forward and
// back-propagation through time, in compiled code with the gates fused (mcgru/models/cpu_scan.py
// builds this file with torch.utils.cpp_extension and calls it through ctypes).
//
// Plain C++17 without torch headers (it compiles in a second or two): the caller passes
// contiguous row-major arrays.
//   forward : projection [T,B,3H] (the input projections W_x x_t of every step), bias [B,3H]
//             (b_x and, in the candidate's third, S of eq. 4: per sample, constant in time),
//             w_hrz [2H,H], w_hh [H,H]; the gates' pre-activations are projection[t] + bias
//             -> states [T+1,B,H] (states[0] = 0, states[t+1] = h_t) and, when keep != 0,
//                gates_rz [T,B,2H] = (r, z), reset_state [T,B,H] = r ⊙ h_{t-1},
//                candidate [T,B,H] = h̃ (what the backward and the weight gradients need).
//   backward: grad_states [T,B,H] and the saved arrays -> grad_gates [T,B,3H] = ∂L/∂projection
//             and grad_bias [B,3H] = its sum over the steps (∂L/∂bias).
// The weight gradients are two large GEMMs over all steps, left to torch.
//
// Rows (batch) are independent through the whole loop, so `threads` threads each take a
// contiguous slice of the batch for every step, with no synchronisation inside the loop.
// Inside a slice, rows go in blocks of ROWS = 4 and the hidden size is padded to whole SIMD
// vectors (zeros), so the small recurrent products [4, K] x [K, N] run in one register-blocked
// kernel (4 rows x 2 vectors of accumulators, the weight rows broadcast-multiplied) and the
// gate arithmetic runs on whole vectors. float32 uses a vectorised exp (Cephes' polynomial,
// ~1 ulp); float64 (for gradcheck) uses std::exp lane by lane.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <thread>
#include <vector>

namespace {

constexpr int ROWS = 4;
constexpr int VECTOR_BYTES = 32;

typedef float f32x8 __attribute__((vector_size(VECTOR_BYTES)));
typedef double f64x4 __attribute__((vector_size(VECTOR_BYTES)));
typedef int32_t i32x8 __attribute__((vector_size(VECTOR_BYTES)));

template <class T> struct Simd;

template <> struct Simd<float> {
  typedef f32x8 V;
  static constexpr int L = 8;
  // exp(x) for x in float32: n = round(x log2 e), r = x - n ln 2 (two-part ln 2), a degree-5
  // polynomial for e^r on [-ln2/2, ln2/2], times 2^n through the exponent bits. x is clamped
  // to [-87.3, 88.3], where the result stays a normal float.
  static inline V exp(V x) {
    const V hi = x > 88.3f ? V{} + 88.3f : x;
    x = (hi < -87.3f) ? V{} - 87.3f : hi;
    V fx = x * 1.44269504088896341f + 0.5f;
    i32x8 n = __builtin_convertvector(fx, i32x8);  // truncation
    V fn = __builtin_convertvector(n, V);
    i32x8 too_big = fn > fx;  // floor for negative fx
    n += too_big;            // -1 where truncation rounded up
    fn = __builtin_convertvector(n, V);
    V r = x - fn * 0.693359375f;
    r = r + fn * 2.12194440e-4f;
    V p = V{} + 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    i32x8 bits = (n + 127) << 23;
    V scale;
    std::memcpy(&scale, &bits, sizeof(V));
    return p * scale;
  }
};

template <> struct Simd<double> {
  typedef f64x4 V;
  static constexpr int L = 4;
  static inline V exp(V x) {
    V y;
    for (int i = 0; i < L; ++i) y[i] = std::exp(x[i]);
    return y;
  }
};

template <class T> inline typename Simd<T>::V load(const T* p) {
  typename Simd<T>::V v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

template <class T> inline void store(T* p, typename Simd<T>::V v) { std::memcpy(p, &v, sizeof(v)); }

template <class T> inline typename Simd<T>::V sigmoid(typename Simd<T>::V x) {
  return T(1) / (T(1) + Simd<T>::exp(-x));
}

template <class T> inline typename Simd<T>::V tanh_(typename Simd<T>::V x) {
  return T(2) / (T(1) + Simd<T>::exp(T(-2) * x)) - T(1);
}

// Keep v in a register: compilers otherwise fold the load into each of the ROWS multiply-adds
// that use it, which makes the kernel bound by loads instead of arithmetic.
template <class V> inline void in_register(V& v) {
#if defined(__x86_64__) || defined(__i386__)
  asm("" : "+x"(v));
#elif defined(__aarch64__)
  asm("" : "+w"(v));
#endif
}

// C[ROWS, NV·L columns from n] += A[ROWS, K] · M[K, same columns]: ROWS x NV accumulators in
// registers, one broadcast of A and NV vector loads of M per k.
template <class T, int NV>
inline void gemm_block(const T* A, int64_t lda, const T* M, int64_t ldm, T* C, int64_t ldc, int64_t K) {
  typedef typename Simd<T>::V V;
  constexpr int L = Simd<T>::L;
  V c[ROWS][NV];
  for (int i = 0; i < ROWS; ++i)
    for (int v = 0; v < NV; ++v) c[i][v] = load(C + i * ldc + v * L);
  for (int64_t k = 0; k < K; ++k, M += ldm) {
    V m[NV];
    for (int v = 0; v < NV; ++v) {
      m[v] = load(M + v * L);
      in_register(m[v]);
    }
    for (int i = 0; i < ROWS; ++i) {
      const T a = A[i * lda + k];
      for (int v = 0; v < NV; ++v) c[i][v] += a * m[v];
    }
  }
  for (int i = 0; i < ROWS; ++i)
    for (int v = 0; v < NV; ++v) store(C + i * ldc + v * L, c[i][v]);
}

// C[ROWS, N] += A[ROWS, K] · M[K, N], row strides lda, ldm, ldc; N a multiple of L.
template <class T>
void gemm_rows(const T* A, int64_t lda, const T* M, int64_t ldm, T* C, int64_t ldc, int64_t K,
               int64_t N) {
  constexpr int L = Simd<T>::L;
  int64_t n = 0;
  for (; n + 3 * L <= N; n += 3 * L) gemm_block<T, 3>(A, lda, M + n, ldm, C + n, ldc, K);
  if (n + 2 * L <= N) {
    gemm_block<T, 2>(A, lda, M + n, ldm, C + n, ldc, K);
    n += 2 * L;
  }
  if (n < N) gemm_block<T, 1>(A, lda, M + n, ldm, C + n, ldc, K);
}

inline int64_t round_up(int64_t x, int64_t m) { return (x + m - 1) / m * m; }

// A zero-filled, 64-byte aligned buffer of n values.
template <class T> struct Buffer {
  T* data;
  explicit Buffer(int64_t n) {
    const size_t bytes = round_up(std::max<int64_t>(n, 1) * sizeof(T), 64);
    data = static_cast<T*>(std::aligned_alloc(64, bytes));
    std::memset(data, 0, bytes);
  }
  ~Buffer() { std::free(data); }
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;
};

// The recurrent weights, padded to Hp = H rounded up to whole vectors (zero padding), in the
// layouts of the four products: forward h·[W_hr; W_hz]^T and (r ⊙ h)·W_hh^T, backward
// ∂(pre h̃)·W_hh and ∂(pre r, z)·[W_hr; W_hz].
template <class T> struct Weights {
  int64_t H, Hp;
  Buffer<T> rz_t;  // [Hp, 2Hp]: column j < Hp is W_hr[j, :], column Hp + j is W_hz[j, :]
  Buffer<T> hh_t;  // [Hp, Hp]: W_hh^T
  Buffer<T> hh;    // [Hp, Hp]: W_hh
  Buffer<T> rz;    // [2Hp, Hp]: rows 0..H-1 W_hr, rows Hp..Hp+H-1 W_hz
  Weights(const T* w_hrz, const T* w_hh, int64_t H_, int64_t Hp_)
      : H(H_), Hp(Hp_), rz_t(Hp_ * 2 * Hp_), hh_t(Hp_ * Hp_), hh(Hp_ * Hp_), rz(2 * Hp_ * Hp_) {
    for (int64_t j = 0; j < H; ++j)
      for (int64_t k = 0; k < H; ++k) {
        rz_t.data[k * 2 * Hp + j] = w_hrz[j * H + k];
        rz_t.data[k * 2 * Hp + Hp + j] = w_hrz[(H + j) * H + k];
        hh_t.data[k * Hp + j] = w_hh[j * H + k];
        hh.data[j * Hp + k] = w_hh[j * H + k];
        rz.data[j * Hp + k] = w_hrz[j * H + k];
        rz.data[(Hp + j) * Hp + k] = w_hrz[(H + j) * H + k];
      }
  }
};

// Copy `rows` rows of H values (row stride `ld`) into a padded block [ROWS, Hp], or back.
template <class T> void gather(T* block, int64_t Hp, const T* src, int64_t ld, int rows, int64_t H) {
  for (int i = 0; i < rows; ++i) std::memcpy(block + i * Hp, src + i * ld, H * sizeof(T));
}
template <class T> void scatter(T* dst, int64_t ld, const T* block, int64_t Hp, int rows, int64_t H) {
  for (int i = 0; i < rows; ++i) std::memcpy(dst + i * ld, block + i * Hp, H * sizeof(T));
}

template <class T>
void forward_rows(const Weights<T>& w, const T* projection, const T* bias, T* states, T* gates_rz,
                  T* reset_state, T* candidate, int64_t T_, int64_t B, int64_t b0, int64_t b1, bool keep) {
  typedef typename Simd<T>::V V;
  constexpr int L = Simd<T>::L;
  const int64_t H = w.H, Hp = w.Hp;
  const int64_t blocks = (b1 - b0 + ROWS - 1) / ROWS;
  Buffer<T> h(blocks * ROWS * Hp);  // h_{t-1} of every row of the slice, padded
  Buffer<T> rz(ROWS * 2 * Hp), rh(ROWS * Hp), n(ROWS * Hp);
  for (int64_t t = 0; t < T_; ++t) {
    const int64_t saved = keep ? t : 0;
    for (int64_t blk = 0; blk < blocks; ++blk) {
      const int64_t row = b0 + blk * ROWS;
      const int rows = static_cast<int>(std::min<int64_t>(ROWS, b1 - row));
      T* hb = h.data + blk * ROWS * Hp;
      const T* px = projection + (t * B + row) * 3 * H;
      const T* pb = bias + row * 3 * H;
      // pre-activations of r, z (eq. 2-3): projection + bias + h · [W_hr; W_hz]^T
      for (int i = 0; i < rows; ++i)
        for (int64_t j = 0; j < H; ++j) {
          rz.data[i * 2 * Hp + j] = px[i * 3 * H + j] + pb[i * 3 * H + j];
          rz.data[i * 2 * Hp + Hp + j] = px[i * 3 * H + H + j] + pb[i * 3 * H + H + j];
          n.data[i * Hp + j] = px[i * 3 * H + 2 * H + j] + pb[i * 3 * H + 2 * H + j];
        }
      gemm_rows<T>(hb, Hp, w.rz_t.data, 2 * Hp, rz.data, 2 * Hp, Hp, 2 * Hp);
      for (int i = 0; i < ROWS; ++i)
        for (int64_t j = 0; j < Hp; j += L) {
          const V r = sigmoid<T>(load(rz.data + i * 2 * Hp + j));
          store(rz.data + i * 2 * Hp + j, r);
          store(rz.data + i * 2 * Hp + Hp + j, sigmoid<T>(load(rz.data + i * 2 * Hp + Hp + j)));
          store(rh.data + i * Hp + j, r * load(hb + i * Hp + j));
        }
      // candidate (eq. 5): tanh(projection + bias + (r ⊙ h) · W_hh^T), then eq. 6
      gemm_rows<T>(rh.data, Hp, w.hh_t.data, Hp, n.data, Hp, Hp, Hp);
      for (int i = 0; i < ROWS; ++i)
        for (int64_t j = 0; j < Hp; j += L) {
          const V c = tanh_<T>(load(n.data + i * Hp + j));
          store(n.data + i * Hp + j, c);
          const V hp = load(hb + i * Hp + j);
          store(hb + i * Hp + j, hp + load(rz.data + i * 2 * Hp + Hp + j) * (c - hp));
        }
      for (int i = rows; i < ROWS; ++i) std::memset(hb + i * Hp, 0, Hp * sizeof(T));  // padding rows
      scatter(states + ((t + 1) * B + row) * H, H, hb, Hp, rows, H);
      if (keep) {
        const int64_t at = saved * B + row;
        for (int i = 0; i < rows; ++i) {
          std::memcpy(gates_rz + (at + i) * 2 * H, rz.data + i * 2 * Hp, H * sizeof(T));
          std::memcpy(gates_rz + (at + i) * 2 * H + H, rz.data + i * 2 * Hp + Hp, H * sizeof(T));
        }
        scatter(reset_state + at * H, H, rh.data, Hp, rows, H);
        scatter(candidate + at * H, H, n.data, Hp, rows, H);
      }
    }
  }
}

template <class T>
void backward_rows(const Weights<T>& w, const T* grad_states, const T* states, const T* gates_rz,
                   const T* candidate, T* grad_gates, T* grad_bias, int64_t T_, int64_t B, int64_t b0,
                   int64_t b1) {
  typedef typename Simd<T>::V V;
  constexpr int L = Simd<T>::L;
  const int64_t H = w.H, Hp = w.Hp;
  const int64_t blocks = (b1 - b0 + ROWS - 1) / ROWS;
  Buffer<T> gh(blocks * ROWS * Hp);  // ∂L/∂h_t of every row of the slice, padded
  Buffer<T> prev(ROWS * Hp), r(ROWS * Hp), z(ROWS * Hp), c(ROWS * Hp);
  Buffer<T> d_rz(ROWS * 2 * Hp), d_n(ROWS * Hp), d_rh(ROWS * Hp), next(ROWS * Hp);
  for (int64_t blk = 0; blk < blocks; ++blk) {
    const int64_t row = b0 + blk * ROWS;
    gather(gh.data + blk * ROWS * Hp, Hp, grad_states + ((T_ - 1) * B + row) * H, H,
           static_cast<int>(std::min<int64_t>(ROWS, b1 - row)), H);
  }
  for (int64_t t = T_ - 1; t >= 0; --t) {
    for (int64_t blk = 0; blk < blocks; ++blk) {
      const int64_t row = b0 + blk * ROWS;
      const int rows = static_cast<int>(std::min<int64_t>(ROWS, b1 - row));
      T* g = gh.data + blk * ROWS * Hp;
      const int64_t at = t * B + row;
      gather(prev.data, Hp, states + at * H, H, rows, H);  // states[t] = h_{t-1}
      for (int i = 0; i < rows; ++i) {
        std::memcpy(r.data + i * Hp, gates_rz + (at + i) * 2 * H, H * sizeof(T));
        std::memcpy(z.data + i * Hp, gates_rz + (at + i) * 2 * H + H, H * sizeof(T));
      }
      gather(c.data, Hp, candidate + at * H, H, rows, H);
      // ∂L/∂(pre z) and ∂L/∂(pre h̃) from ∂L/∂h_t through eq. 6 and the tanh of eq. 5
      for (int i = 0; i < ROWS; ++i)
        for (int64_t j = 0; j < Hp; j += L) {
          const V gi = load(g + i * Hp + j), zi = load(z.data + i * Hp + j), ci = load(c.data + i * Hp + j);
          store(d_rz.data + i * 2 * Hp + Hp + j, gi * (ci - load(prev.data + i * Hp + j)) * zi * (T(1) - zi));
          store(d_n.data + i * Hp + j, gi * zi * (T(1) - ci * ci));
          store(d_rh.data + i * Hp + j, V{});
        }
      // ∂L/∂(r ⊙ h_{t-1}) = ∂(pre h̃) · W_hh, then ∂L/∂(pre r) through the sigmoid of eq. 2
      gemm_rows<T>(d_n.data, Hp, w.hh.data, Hp, d_rh.data, Hp, Hp, Hp);
      for (int i = 0; i < ROWS; ++i)
        for (int64_t j = 0; j < Hp; j += L) {
          const V ri = load(r.data + i * Hp + j);
          store(d_rz.data + i * 2 * Hp + j, load(d_rh.data + i * Hp + j) * load(prev.data + i * Hp + j) * ri * (T(1) - ri));
        }
      T* out = grad_gates + at * 3 * H;
      T* sum = grad_bias + row * 3 * H;  // rows of this slice only: no other thread writes them
      for (int i = 0; i < rows; ++i)
        for (int64_t j = 0; j < H; ++j) {
          const T dr = d_rz.data[i * 2 * Hp + j], dz = d_rz.data[i * 2 * Hp + Hp + j], dn = d_n.data[i * Hp + j];
          out[i * 3 * H + j] = dr;
          out[i * 3 * H + H + j] = dz;
          out[i * 3 * H + 2 * H + j] = dn;
          sum[i * 3 * H + j] += dr;
          sum[i * 3 * H + H + j] += dz;
          sum[i * 3 * H + 2 * H + j] += dn;
        }
      if (t == 0) continue;
      // ∂L/∂h_{t-1} = ∂L/∂states[t-1] + ∂L/∂h_t ⊙ (1 - z) + ∂L/∂(r ⊙ h) ⊙ r
      //               + ∂(pre r, z) · [W_hr; W_hz]
      gather(next.data, Hp, grad_states + ((t - 1) * B + row) * H, H, rows, H);
      for (int i = 0; i < ROWS; ++i)
        for (int64_t j = 0; j < Hp; j += L) {
          const V zi = load(z.data + i * Hp + j);
          store(next.data + i * Hp + j, load(next.data + i * Hp + j) + load(g + i * Hp + j) * (T(1) - zi)
                                            + load(d_rh.data + i * Hp + j) * load(r.data + i * Hp + j));
        }
      gemm_rows<T>(d_rz.data, 2 * Hp, w.rz.data, Hp, next.data, Hp, 2 * Hp, Hp);
      for (int i = rows; i < ROWS; ++i) std::memset(next.data + i * Hp, 0, Hp * sizeof(T));
      std::memcpy(g, next.data, ROWS * Hp * sizeof(T));
    }
  }
}

// Run body(b0, b1) on `threads` contiguous slices of [0, B) (whole row blocks where possible).
template <class F> void split_batch(int64_t B, int threads, F body) {
  const int64_t per = round_up((B + std::max(threads, 1) - 1) / std::max(threads, 1), ROWS);
  std::vector<std::thread> pool;
  int64_t b0 = per;
  for (; b0 < B; b0 += per) pool.emplace_back(body, b0, std::min(B, b0 + per));
  body(int64_t(0), std::min(B, per));
  for (auto& thread : pool) thread.join();
}

template <class T>
int forward(const T* projection, const T* bias, const T* w_hrz, const T* w_hh, T* states, T* gates_rz,
            T* reset_state, T* candidate, int64_t T_, int64_t B, int64_t H, int keep, int threads) {
  const Weights<T> w(w_hrz, w_hh, H, round_up(H, Simd<T>::L));
  std::memset(states, 0, B * H * sizeof(T));
  split_batch(B, threads, [&](int64_t b0, int64_t b1) {
    forward_rows<T>(w, projection, bias, states, gates_rz, reset_state, candidate, T_, B, b0, b1, keep != 0);
  });
  return 0;
}

template <class T>
int backward(const T* grad_states, const T* states, const T* gates_rz, const T* candidate,
             const T* w_hrz, const T* w_hh, T* grad_gates, T* grad_bias, int64_t T_, int64_t B, int64_t H,
             int threads) {
  const Weights<T> w(w_hrz, w_hh, H, round_up(H, Simd<T>::L));
  std::memset(grad_bias, 0, B * 3 * H * sizeof(T));
  split_batch(B, threads, [&](int64_t b0, int64_t b1) {
    backward_rows<T>(w, grad_states, states, gates_rz, candidate, grad_gates, grad_bias, T_, B, b0, b1);
  });
  return 0;
}

}  // namespace

extern "C" {

#define MCGRU_SCAN(SUFFIX, T)                                                                          \
  int mcgru_scan_forward_##SUFFIX(const T* projection, const T* bias, const T* w_hrz, const T* w_hh,      \
                                  T* states, T* gates_rz, T* reset_state, T* candidate, int64_t steps,   \
                                  int64_t batch, int64_t hidden, int keep, int threads) {               \
    return forward<T>(projection, bias, w_hrz, w_hh, states, gates_rz, reset_state, candidate, steps,  \
                      batch, hidden, keep, threads);                                                  \
  }                                                                                                   \
  int mcgru_scan_backward_##SUFFIX(const T* grad_states, const T* states, const T* gates_rz,            \
                                   const T* candidate, const T* w_hrz, const T* w_hh, T* grad_gates,    \
                                   T* grad_bias, int64_t steps, int64_t batch, int64_t hidden,          \
                                   int threads) {                                                     \
    return backward<T>(grad_states, states, gates_rz, candidate, w_hrz, w_hh, grad_gates, grad_bias,   \
                       steps, batch, hidden, threads);                                                \
  }

MCGRU_SCAN(f32, float)
MCGRU_SCAN(f64, double)

}  // extern "C"
