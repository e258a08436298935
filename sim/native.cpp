// Multilinear particle <-> lattice transfers, the quadratic B-spline splat, the extrapolation, the
// Poisson operator's stencil and the multigrid's transfers for CPU tensors (sim/native.py builds and
// loads this).
//
// The same arithmetic as sim/transfer.py's eager stencil path: a point x (metres) sits at
// q = x / dx - offset lattice samples along each axis, clamped to [0, n - 1]; its 2^D corners are
// the samples floor(q) (at most n - 2) and the next one, weighted by the product of 1 - f and f.
// An axis of one sample reads that sample wherever the point is. Eager torch builds the (2^D, N)
// index and weight tensors in a dozen passes over memory; here each particle's corners are
// computed once, in registers.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

namespace {

// One particle's place on a lattice: the lowest corner's flat index and, per axis, the weights of
// the lower and upper corner and the flat step to the upper one (0 on a one-sample axis).
template <typename T, int D>
struct Corners {
  int64_t base;
  int64_t low0;      // lattice index of the lowest corner along axis 0
  int64_t step[D];
  T w[D][2];
};

// Along one axis of n samples: the lower corner's index of a point at q samples and its fraction.
template <typename T>
inline int64_t lower_corner(T q, int64_t n, T* frac) {
  const T top = static_cast<T>(n - 1);
  if (!(q > 0)) q = 0;     // also a NaN coordinate: the first sample, never an index made from it
  if (q > top) q = top;
  int64_t i = static_cast<int64_t>(q);
  if (i > n - 2) i = n > 1 ? n - 2 : 0;
  *frac = n > 1 ? q - static_cast<T>(i) : T(0);
  return i;
}

template <typename T, int D>
inline Corners<T, D> locate(const T* xp, T inv_dx, const T* off, const int64_t* n, const int64_t* stride) {
  Corners<T, D> c;
  c.base = 0;
  c.low0 = 0;
  for (int a = 0; a < D; ++a) {
    T f;
    const int64_t i = lower_corner<T>(xp[a] * inv_dx - off[a], n[a], &f);
    c.w[a][0] = 1 - f;
    c.w[a][1] = f;
    c.step[a] = n[a] > 1 ? stride[a] : 0;
    c.base += i * stride[a];
    if (a == 0) c.low0 = i;
  }
  return c;
}

// The 2^D corners' flat indices and weights, the last axis fastest.
template <typename T, int D>
inline void corners(const Corners<T, D>& c, int64_t* at, T* w) {
  if constexpr (D == 2) {
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j) {
        at[i * 2 + j] = c.base + i * c.step[0] + j * c.step[1];
        w[i * 2 + j] = c.w[0][i] * c.w[1][j];
      }
  } else {
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j) {
        const T wij = c.w[0][i] * c.w[1][j];
        for (int k = 0; k < 2; ++k) {
          at[i * 4 + j * 2 + k] = c.base + i * c.step[0] + j * c.step[1] + k * c.step[2];
          w[i * 4 + j * 2 + k] = wij * c.w[2][k];
        }
      }
  }
}

struct Lattice {
  std::vector<int64_t> n, stride;
  int64_t size = 1;
  explicit Lattice(const std::vector<int64_t>& shape) : n(shape), stride(shape.size()) {
    for (int a = static_cast<int>(shape.size()) - 1; a >= 0; --a) {
      stride[a] = size;
      size *= shape[a];
    }
  }
  explicit Lattice(const torch::Tensor& t) : Lattice(std::vector<int64_t>(t.sizes().begin(), t.sizes().end())) {}
};

// A 1D to 3D lattice seen as 3D, with ``lead`` leading axes of one sample added: a neighbour along
// them is never on the lattice, so the grid kernels below (extrapolation, Poisson operator, multigrid
// transfers) are written once, for 3D.
struct Lattice3 {
  int64_t n[3], st[3], size;
  int lead;
  explicit Lattice3(const Lattice& L) : size(L.size), lead(3 - static_cast<int>(L.n.size())) {
    for (int a = 0; a < 3; ++a) {
      n[a] = a < lead ? 1 : L.n[a - lead];
      st[a] = a < lead ? L.size : L.stride[a - lead];
    }
  }
};

// Slabs of axis-0 planes holding about equal shares of the particles' planes, for ``parts`` threads:
// particle p loads planes plane[p] .. plane[p] + span - 1 (those on the lattice). Returns the slab
// bounds 0 = b_0 <= b_1 <= ... = n0. A dam break's liquid fills a quarter of axis 0: equal slabs of
// the lattice left one of two threads all the work.
inline std::vector<int64_t> balanced_slabs(const std::vector<int32_t>& plane, int64_t n0, int span, int64_t parts) {
  std::vector<int64_t> load(n0, 0);
  for (const int32_t first : plane)
    for (int s = 0; s < span; ++s)
      if (first + s >= 0 && first + s < n0) ++load[first + s];
  int64_t total = 0;
  for (int64_t i = 0; i < n0; ++i) total += load[i];
  std::vector<int64_t> bound{0};
  int64_t seen = 0;
  for (int64_t i = 0; i < n0 && static_cast<int64_t>(bound.size()) < parts; ++i) {
    seen += load[i];
    if (seen * parts >= total * static_cast<int64_t>(bound.size())) bound.push_back(i + 1);
  }
  bound.push_back(n0);
  return bound;
}

// The splats' parallel loop: slabs of axis-0 planes in parallel (balanced_slabs; first(p), the lowest
// of the ``span`` planes particle p loads), each slab scanning all particles in their order and calling
// each(p, lo, hi, all) for those that load one of its planes [lo, hi) (``all``: the slab is the whole
// lattice). Each sample's sum runs over the particles in the same order whatever the slabs, so the
// result is bit for bit the serial one (and deterministic, which replays and resumes rely on).
template <typename First, typename Each>
void over_slabs(int64_t N, int64_t n0, int span, First first, Each each) {
  const int64_t parts = std::min<int64_t>(at::get_num_threads(), n0);
  std::vector<int64_t> bound{0, n0};
  std::vector<int32_t> plane;     // each particle's lowest plane, so a slab skips the others cheaply
  if (parts > 1) {
    plane.resize(N);
    at::parallel_for(0, N, 16384, [&](int64_t lo, int64_t hi) {
      for (int64_t p = lo; p < hi; ++p) plane[p] = static_cast<int32_t>(first(p));
    });
    bound = balanced_slabs(plane, n0, span, parts);
  }
  at::parallel_for(0, static_cast<int64_t>(bound.size()) - 1, 1, [&](int64_t s0, int64_t s1) {
    const int64_t lo = bound[s0], hi = bound[s1];
    if (lo >= hi) return;
    const bool all = lo == 0 && hi == n0;
    for (int64_t p = 0; p < N; ++p)
      if (all || (plane[p] + span > lo && plane[p] < hi)) each(p, lo, hi, all);
  });
}

// CC: the channel count when known at compile time (the common 0 to 4, unrolled), else -1 and C.
template <typename T, int D, int CC>
void splat_kernel(const T* x, const T* v, int64_t N, int64_t C_, T dx, const double* offset, const Lattice& L, T* out) {
  const int64_t C = CC >= 0 ? CC : C_;
  T off[D];
  for (int a = 0; a < D; ++a) off[a] = static_cast<T>(offset[a]);
  const T inv = 1 / dx;
  constexpr int K = 1 << D;
  const int64_t corner_rows = K / 2;   // corners [0, K/2) lie on the lower axis-0 plane, the rest on the upper
  const int64_t n0 = L.n[0];
  auto first = [&](int64_t p) {
    T f;
    return lower_corner<T>(x[p * D] * inv - off[0], n0, &f);
  };
  over_slabs(N, n0, n0 > 1 ? 2 : 1, first, [&](int64_t p, int64_t lo, int64_t hi, bool all) {
    const Corners<T, D> c = locate<T, D>(x + p * D, inv, off, L.n.data(), L.stride.data());
    const int64_t up0 = c.low0 + (c.step[0] ? 1 : 0);
    int64_t at[K];
    T w[K];
    corners<T, D>(c, at, w);
    const int k0 = all || c.low0 >= lo ? 0 : static_cast<int>(corner_rows);
    const int k1 = all || up0 < hi ? K : static_cast<int>(corner_rows);
    const T* vp = v + p * C;
    for (int k = k0; k < k1; ++k) {
      T* o = out + at[k] * (C + 1);
      for (int64_t ch = 0; ch < C; ++ch) o[ch] += w[k] * vp[ch];
      o[C] += w[k];
    }
  });
}

// Along one axis: the first of the three quadratic B-spline samples of a point at q samples.
template <typename T>
inline int64_t quadratic_base(T q) {
  // a NaN or huge coordinate would make an undefined integer: it gets samples far off the lattice
  return std::abs(q) < T(1e9) ? static_cast<int64_t>(std::floor(q + T(0.5))) - 1 : int64_t(-16);
}

// The first sample and the three weights (0 for a sample off the lattice), as sim/transfer.py's
// quadratic_stencil.
template <typename T>
inline int64_t quadratic_weights(T q, int64_t n, T* w) {
  const int64_t base = quadratic_base<T>(q);
  for (int j = 0; j < 3; ++j) {
    const int64_t i = base + j;
    const T t = std::abs(q - static_cast<T>(i));
    const T r = std::max(T(1.5) - t, T(0));
    const T wt = t < T(0.5) ? T(0.75) - t * t : T(0.5) * (r * r);
    w[j] = i >= 0 && i < n ? wt : T(0);
  }
  return base;
}

// Σ_p w_pk · values_p and Σ_p w_pk with the quadratic B-spline (support 1.5 cells, 3^D samples),
// channels last, into out (*shape, C + 1); slabs of axis 0 as splat_kernel's.
template <typename T, int D, int CC>
void splat_quadratic_kernel(const T* x, const T* v, int64_t N, int64_t C_, T dx, const double* offset, const Lattice& L,
                            T* out) {
  const int64_t C = CC >= 0 ? CC : C_;
  T off[D];
  for (int a = 0; a < D; ++a) off[a] = static_cast<T>(offset[a]);
  const T inv = 1 / dx;
  auto first = [&](int64_t p) { return quadratic_base<T>(x[p * D] * inv - off[0]); };
  over_slabs(N, L.n[0], 3, first, [&](int64_t p, int64_t lo, int64_t hi, bool) {
    T w[D][3];
    int64_t base[D];
    for (int a = 0; a < D; ++a) base[a] = quadratic_weights<T>(x[p * D + a] * inv - off[a], L.n[a], w[a]);
    const T* vp = v + p * C;
    auto add = [&](int64_t at, T wk) {
      T* o = out + at * (C + 1);
      for (int64_t ch = 0; ch < C; ++ch) o[ch] += wk * vp[ch];
      o[C] += wk;
    };
    for (int i = 0; i < 3; ++i) {
      const int64_t i0 = base[0] + i;
      if (i0 < lo || i0 >= hi || w[0][i] == T(0)) continue;
      for (int j = 0; j < 3; ++j) {
        if (w[1][j] == T(0)) continue;
        const int64_t at01 = i0 * L.stride[0] + (base[1] + j) * L.stride[1];
        // the eager product's order: the last axis's weight times the one before, and so on
        if constexpr (D == 2) {
          add(at01, w[1][j] * w[0][i]);
        } else {
          for (int k = 0; k < 3; ++k)
            if (w[2][k] != T(0)) add(at01 + (base[2] + k) * L.stride[2], (w[2][k] * w[1][j]) * w[0][i]);
        }
      }
    }
  });
}

// out[(ch * N + p) * ostride + ooff]: (C, N) with ostride 1, one component of (C, N, d) with ostride d.
template <typename T, int D, int CC>
void sample_kernel(const T* f, const T* x, int64_t N, int64_t C_, T dx, const double* offset, const Lattice& L, T* out,
                   int64_t ostride, int64_t ooff) {
  const int64_t C = CC >= 0 ? CC : C_;
  T off[D];
  for (int a = 0; a < D; ++a) off[a] = static_cast<T>(offset[a]);
  const T inv = 1 / dx;
  constexpr int K = 1 << D;
  at::parallel_for(0, N, 2048, [&](int64_t lo, int64_t hi) {
    for (int64_t p = lo; p < hi; ++p) {
      const Corners<T, D> c = locate<T, D>(x + p * D, inv, off, L.n.data(), L.stride.data());
      int64_t at[K];
      T w[K];
      corners<T, D>(c, at, w);
      for (int64_t ch = 0; ch < C; ++ch) {
        const T* fc = f + ch * L.size;
        T acc = 0;
        for (int k = 0; k < K; ++k) acc += w[k] * fc[at[k]];
        out[(ch * N + p) * ostride + ooff] = acc;
      }
    }
  });
}

// sim/extrapolate.py's extrapolation: per layer, every invalid sample with a valid axis neighbour
// takes the mean of its valid neighbours (outside the lattice counts as invalid), summed in the eager
// path's order, (lo_0 + hi_0) + (lo_1 + hi_1) [+ (lo_2 + hi_2)], so the result is the same bit for
// bit. Only the first layer scans the lattice: the samples a layer can add are the invalid
// neighbours of those the layer before added (the eager path, and this one before, scanned every
// sample every layer, though all but a thin shell around the liquid is settled).
// (On the padded axes of Lattice3 no neighbour is valid: the (0 + 0) terms they add in front of the
// sums change no value.)
template <typename T>
struct Extrapolation : Lattice3 {
  int64_t B;
  T* f;
  bool* valid;

  Extrapolation(T* field, bool* mask, int64_t channels, const Lattice& L) : Lattice3(L), B(channels), f(field), valid(mask) {}

  void coords(int64_t at, int64_t* c) const {
    for (int a = 0; a < 3; ++a) {
      c[a] = at / st[a];
      at %= st[a];
    }
  }

  // The new values of the invalid sample at lattice index c (flat ``at``) into out[B], read from the
  // field ``from`` (B, size); false when it has no valid neighbour.
  bool mean_of_valid(const T* from, int64_t at, const int64_t* c, T* out) const {
    bool ok[3][2];
    for (int a = 0; a < 3; ++a) {
      ok[a][0] = c[a] > 0 && valid[at - st[a]];
      ok[a][1] = c[a] + 1 < n[a] && valid[at + st[a]];
    }
    T count = 0;
    for (int a = 0; a < 3; ++a) count += T(ok[a][0]) + T(ok[a][1]);
    if (!(count > 0)) return false;
    for (int64_t b = 0; b < B; ++b) {
      const T* fb = from + b * size + at;
      T total = 0;
      for (int a = 0; a < 3; ++a) total += (ok[a][0] ? fb[-st[a]] : T(0)) + (ok[a][1] ? fb[st[a]] : T(0));
      out[b] = total / count;
    }
    return true;
  }

  // Every sample's neighbours are read before any of this layer's values is written.
  void commit(const std::vector<int64_t>& added, const std::vector<T>& values) {
    for (size_t i = 0; i < added.size(); ++i) {
      for (int64_t b = 0; b < B; ++b) f[b * size + added[i]] = values[i * B + b];
      valid[added[i]] = true;
    }
  }

  // The first layer (none when not ``add``), which also writes the field f from ``src`` (B, size; f
  // itself when in place): valid samples copied, the others 0 until a layer reaches them. Rows (i, j)
  // in parallel, their lists joined in order. A row with no valid sample in it or in its four
  // neighbour rows has nothing to add and is zeroed whole: at the paper's grids the liquid's shell is a few per cent of the rows, and
  // testing every sample's six neighbours was most of the extrapolation's time.
  std::vector<int64_t> first_layer(const T* src, bool add) {
    const int64_t rows = n[0] * n[1];
    std::vector<char> any(rows);
    at::parallel_for(0, rows, 256, [&](int64_t lo, int64_t hi) {
      for (int64_t r = lo; r < hi; ++r) any[r] = std::memchr(valid + r * n[2], 1, n[2]) != nullptr;
    });
    const int threads = std::max(1, at::get_num_threads());
    std::vector<std::vector<int64_t>> part_at(threads);
    std::vector<std::vector<T>> part_val(threads);
    const int64_t chunk = (rows + threads - 1) / threads;
    at::parallel_for(0, threads, 1, [&](int64_t t0, int64_t t1) {
      std::vector<T> tmp(B);
      for (int64_t t = t0; t < t1; ++t)
        for (int64_t row = t * chunk; row < std::min(rows, (t + 1) * chunk); ++row) {
          const int64_t i = row / n[1], j = row % n[1], start = row * n[2];
          const bool near = any[row] || (j > 0 && any[row - 1]) || (j + 1 < n[1] && any[row + 1]) ||
                            (i > 0 && any[row - n[1]]) || (i + 1 < n[0] && any[row + n[1]]);
          if (!near) {
            for (int64_t b = 0; b < B; ++b) std::fill_n(f + b * size + start, n[2], T(0));
            continue;
          }
          for (int64_t k = 0; k < n[2]; ++k) {
            const int64_t c[3] = {i, j, k};
            const int64_t at = start + k;
            if (valid[at]) {
              if (src != f)
                for (int64_t b = 0; b < B; ++b) f[b * size + at] = src[b * size + at];
              continue;
            }
            if (add && mean_of_valid(src, at, c, tmp.data())) {
              part_at[t].push_back(at);
              part_val[t].insert(part_val[t].end(), tmp.begin(), tmp.end());
            }
            for (int64_t b = 0; b < B; ++b) f[b * size + at] = T(0);   // only valid samples are read
          }
        }
    });
    std::vector<int64_t> added;
    std::vector<T> values;
    for (int t = 0; t < threads; ++t) {
      added.insert(added.end(), part_at[t].begin(), part_at[t].end());
      values.insert(values.end(), part_val[t].begin(), part_val[t].end());
    }
    commit(added, values);
    return added;
  }

  // A later layer: the invalid neighbours of the samples the last layer added, each listed once
  // (``queued`` marks them; a listed sample is valid once its layer is committed, so the marks never
  // need clearing: sorting the list to drop repeats took most of a layer at the paper's grids).
  std::vector<char> queued;
  std::vector<int64_t> next_layer(const std::vector<int64_t>& last) {
    if (queued.empty()) queued.assign(size, 0);
    std::vector<int64_t> cand;
    cand.reserve(last.size() * 2);
    for (const int64_t at : last) {
      int64_t c[3];
      coords(at, c);
      for (int a = 0; a < 3; ++a) {
        if (c[a] > 0 && !valid[at - st[a]] && !queued[at - st[a]]) {
          queued[at - st[a]] = 1;
          cand.push_back(at - st[a]);
        }
        if (c[a] + 1 < n[a] && !valid[at + st[a]] && !queued[at + st[a]]) {
          queued[at + st[a]] = 1;
          cand.push_back(at + st[a]);
        }
      }
    }
    std::vector<T> values(cand.size() * B);
    at::parallel_for(0, static_cast<int64_t>(cand.size()), 4096, [&](int64_t lo, int64_t hi) {
      for (int64_t i = lo; i < hi; ++i) {   // each has a valid neighbour: the one that put it on the list
        int64_t c[3];
        coords(cand[i], c);
        mean_of_valid(f, cand[i], c, values.data() + i * B);
      }
    });
    commit(cand, values);
    return cand;
  }
};

// A MAC velocity's d face lattices, one channel each, read at a point as sample_kernel reads them
// (the same corners, weights and summation order, so the result is the same bit for bit).
template <typename T, int D>
struct FaceVelocity {
  const T* f[D];
  const Lattice* L[D];
  T off[D][D];
  T inv;

  T component(const T* y, int a) const {
    constexpr int K = 1 << D;
    const Corners<T, D> c = locate<T, D>(y, inv, off[a], L[a]->n.data(), L[a]->stride.data());
    int64_t at[K];
    T w[K];
    corners<T, D>(c, at, w);
    T acc = 0;
    for (int k = 0; k < K; ++k) acc += w[k] * f[a][at[k]];
    return acc;
  }
};

// liquidctl.deform.integrate: ``steps`` classical RK4 steps of each point through the face velocity,
// in the eager code's order of operations (y + (dt/2)·k1, ..., y + (dt/6)·(((k1 + 2k2) + 2k3) + k4)),
// without its ten (N, d) temporaries per step. Blocks of points go through each stage one face
// lattice at a time, as the separate transfers did: a point at a time, alternating the d lattices,
// was slower than them.
template <typename T, int D>
void rk4_kernel(const FaceVelocity<T, D>& V, const T* x, int64_t N, int64_t steps, T half, T full, T sixth, T* out) {
  constexpr int B = 64;
  at::parallel_for(0, (N + B - 1) / B, 16, [&](int64_t lo, int64_t hi) {
    T y[B][D], q[B][D], k[4][B][D];
    for (int64_t blk = lo; blk < hi; ++blk) {
      const int64_t p0 = blk * B, n = std::min<int64_t>(B, N - p0);
      for (int64_t i = 0; i < n; ++i)
        for (int a = 0; a < D; ++a) y[i][a] = x[(p0 + i) * D + a];
      for (int64_t s = 0; s < steps; ++s) {
        for (int st = 0; st < 4; ++st) {
          const T(*from)[D] = st == 0 ? y : q;
          for (int a = 0; a < D; ++a)
            for (int64_t i = 0; i < n; ++i) k[st][i][a] = V.component(from[i], a);
          if (st == 3) break;
          const T c = st == 2 ? full : half;
          for (int64_t i = 0; i < n; ++i)
            for (int a = 0; a < D; ++a) q[i][a] = y[i][a] + c * k[st][i][a];
        }
        for (int64_t i = 0; i < n; ++i)
          for (int a = 0; a < D; ++a)
            y[i][a] = y[i][a] + sixth * (((k[0][i][a] + T(2) * k[1][i][a]) + T(2) * k[2][i][a]) + k[3][i][a]);
      }
      for (int64_t i = 0; i < n; ++i)
        for (int a = 0; a < D; ++a) out[(p0 + i) * D + a] = y[i][a];
    }
  });
}

// liquidctl.deform._cell_of along an axis of ``cells`` cells: floor(si), at most cells - 1.
template <typename T>
inline int64_t lower_cell(T si, int64_t cells) {
  return std::min<int64_t>(static_cast<int64_t>(std::floor(si)), cells - 1);
}

// A rectilinear lattice's node coordinates per axis (increasing, cells), for the flow map's nodes, with
// a table per axis of the interval holding each bucket's start (buckets of the narrowest interval's width,
// so at most one node falls inside a bucket): a lookup and at most a step instead of a binary search
// (its unpredictable branches were the largest part of the map's own time in a profile).
template <typename T, int D>
struct Rectilinear {
  const T* c[D];
  int64_t K[D];
  std::vector<int32_t> table[D];
  std::vector<T> inv_length[D];     // 1 / (c_i+1 - c_i), as liquidctl.deform._fractional_index has them
  T inv_width[D];

  explicit Rectilinear(const std::vector<torch::Tensor>& coords) {
    for (int a = 0; a < D; ++a) {
      TORCH_CHECK(coords[a].dim() == 1 && coords[a].size(0) >= 2 && coords[a].is_contiguous(), "node coordinates (K >= 2,)");
      c[a] = coords[a].data_ptr<T>();
      K[a] = coords[a].size(0);
      T width = c[a][1] - c[a][0];
      for (int64_t i = 1; i + 1 < K[a]; ++i) width = std::min(width, c[a][i + 1] - c[a][i]);
      TORCH_CHECK(width > 0, "node coordinates must increase");
      inv_length[a].resize(K[a] - 1);
      for (int64_t i = 0; i + 1 < K[a]; ++i) inv_length[a][i] = T(1) / (c[a][i + 1] - c[a][i]);
      const double span = static_cast<double>(c[a][K[a] - 1] - c[a][0]);
      const int64_t buckets = std::min<int64_t>(static_cast<int64_t>(span / width) + 2, int64_t(1) << 22);
      inv_width[a] = static_cast<T>((buckets - 1) / span);
      table[a].resize(buckets);
      int64_t i = 0;
      for (int64_t b = 0; b < buckets; ++b) {
        const T q = c[a][0] + static_cast<T>(b / static_cast<double>(inv_width[a]));
        while (i < K[a] - 2 && c[a][i + 1] <= q) ++i;
        table[a][b] = static_cast<int32_t>(i);
      }
    }
  }

  // liquidctl.deform._fractional_index along axis a: q clamped to the coordinates, the interval
  // [c_i, c_i+1) holding it (the last one for q at the end), and i + (q - c_i) · 1 / (c_i+1 - c_i).
  T index(T q, int a) const {
    const T* ca = c[a];
    const int64_t k = K[a];
    if (!(q >= ca[0])) q = ca[0];     // also NaN: the first node, never an index made from it
    if (q > ca[k - 1]) q = ca[k - 1];
    int64_t b = static_cast<int64_t>((q - ca[0]) * inv_width[a]);
    b = std::min<int64_t>(b, static_cast<int64_t>(table[a].size()) - 1);
    int64_t i = table[a][b];
    while (i < k - 2 && ca[i + 1] <= q) ++i;    // the bucket's rounding, either way
    while (i > 0 && ca[i] > q) --i;
    return static_cast<T>(i) + (q - ca[i]) * inv_length[a][i];
  }

  // Point xp's fractional indices si[D]; returns its cell's row-major flat index.
  int64_t cell(const T* xp, T h, T* si) const {
    int64_t flat = 0;
    for (int a = 0; a < D; ++a) {
      si[a] = index(xp[a] / h, a);
      flat = flat * (K[a] - 1) + lower_cell(si[a], K[a] - 1);
    }
    return flat;
  }
};

template <typename T, int D>
void lattice_index_kernel(const T* x, const int64_t* rows, int64_t P, const Rectilinear<T, D>& R, T h, T* si, int64_t* flat) {
  at::parallel_for(0, P, 4096, [&](int64_t lo, int64_t hi) {
    for (int64_t p = lo; p < hi; ++p) flat[p] = R.cell(x + (rows ? rows[p] : p) * D, h, si + p * D);
  });
}

// liquidctl.deform.map_warp's use of one lattice: point rows[p], at fractional indices si[p] in cell
// flat[p], takes x + h · D(si) (multilinear in the node displacements D, cells) where its bound
// Σ_a 4 t_a (1 - t_a) worst_a[cell] is at most tol (and ok[cell], when given); the others are
// returned in their order.
template <typename T, int D>
int64_t map_take_kernel(const T* x, T* y, const int64_t* rows, const T* si, const int64_t* flat, int64_t P, T h,
                        const T* const* worst, const bool* ok, const T* disp, const Lattice& L, T tol, int64_t* left) {
  std::vector<uint8_t> taken(P);
  constexpr int K = 1 << D;
  const T zero[D] = {};
  at::parallel_for(0, P, 4096, [&](int64_t lo, int64_t hi) {
    for (int64_t p = lo; p < hi; ++p) {
      const T* sp = si + p * D;
      const int64_t f = flat[p];
      T bound = 0;
      for (int a = 0; a < D; ++a) {
        const T t = sp[a] - static_cast<T>(lower_cell(sp[a], L.n[a] - 1));
        bound = bound + T(4) * t * (T(1) - t) * worst[a][f];
      }
      taken[p] = bound <= tol && (!ok || ok[f]);     // an inf bound times t = 0 is NaN: not taken
      if (!taken[p]) continue;
      const Corners<T, D> c = locate<T, D>(sp, T(1), zero, L.n.data(), L.stride.data());
      int64_t at[K];
      T w[K];
      corners<T, D>(c, at, w);
      const int64_t r = rows[p];
      for (int a = 0; a < D; ++a) {
        const T* fa = disp + a * L.size;
        T acc = 0;
        for (int k = 0; k < K; ++k) acc += w[k] * fa[at[k]];
        y[r * D + a] = x[r * D + a] + acc * h;
      }
    }
  });
  int64_t n = 0;
  for (int64_t p = 0; p < P; ++p)
    if (!taken[p]) left[n++] = rows[p];
  return n;
}

// The kernel instance for d dimensions and C channels.
template <typename T, int D, int CC>
struct SplatKernel {
  static constexpr auto fn = splat_kernel<T, D, CC>;
};
template <typename T, int D, int CC>
struct SplatQuadraticKernel {
  static constexpr auto fn = splat_quadratic_kernel<T, D, CC>;
};
template <typename T, int D, int CC>
struct SampleKernel {
  static constexpr auto fn = sample_kernel<T, D, CC>;
};
template <typename T, template <typename, int, int> class K, int D>
auto pick_channels(int64_t C) {
  switch (C) {
    case 0: return K<T, D, 0>::fn;
    case 1: return K<T, D, 1>::fn;
    case 2: return K<T, D, 2>::fn;
    case 3: return K<T, D, 3>::fn;
    case 4: return K<T, D, 4>::fn;
    default: return K<T, D, -1>::fn;
  }
}
template <typename T, template <typename, int, int> class K>
auto pick(int64_t d, int64_t C) {
  return d == 2 ? pick_channels<T, K, 2>(C) : pick_channels<T, K, 3>(C);
}

void check(const torch::Tensor& x, int64_t d) {
  TORCH_CHECK(x.device().is_cpu(), "native transfers take CPU tensors");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == d, "points must be (N, d)");
}

}  // namespace

// The weighted means of splat's sums acc (*shape, C + 1) channels-last: (C + 1, *shape), channel c < C
// acc_c / max(w, 1e-12) where the weight sum w > 0 and 0 elsewhere, channel C the weight sums; what
// sim/transfer.py's p2g made of them with torch.where (bit for bit: the same division), in one pass.
template <typename T>
torch::Tensor weighted_means(const torch::Tensor& acc, int64_t C) {
  std::vector<int64_t> shape(acc.sizes().begin(), acc.sizes().end() - 1);
  shape.insert(shape.begin(), C + 1);
  auto res = torch::empty(shape, acc.options());
  const int64_t size = acc.numel() / (C + 1);
  const T* a = acc.data_ptr<T>();
  T* r = res.data_ptr<T>();
  at::parallel_for(0, size, 1 << 14, [&](int64_t lo, int64_t hi) {
    for (int64_t k = lo; k < hi; ++k) {
      const T w = a[k * (C + 1) + C];
      for (int64_t c = 0; c < C; ++c) r[c * size + k] = w > 0 ? a[k * (C + 1) + c] / std::max(w, T(1e-12)) : T(0);
      r[C * size + k] = w;
    }
  });
  return res;
}

// Sum over particles of w * values and of w per lattice sample: (C + 1, *shape), the weight sums last.
// x (N, d) metres; values (N, C), C >= 0. ``means``: the C channels are weighted_means' (contiguous).
torch::Tensor splat(torch::Tensor x, torch::Tensor values, double dx, std::vector<double> offset,
                    std::vector<int64_t> shape, bool quadratic, bool means) {
  const int64_t d = static_cast<int64_t>(shape.size());
  TORCH_CHECK(d == 2 || d == 3, "2D or 3D lattices");
  TORCH_CHECK(static_cast<int64_t>(offset.size()) == d, "one offset per axis");
  check(x, d);
  x = x.contiguous();
  values = values.to(x.scalar_type()).contiguous();
  TORCH_CHECK(values.dim() == 2 && values.size(0) == x.size(0), "values must be (N, C)");
  const Lattice L(shape);
  // accumulated channels last (a corner's C + 1 sums share a cache line), returned as a channels-first
  // view of that memory (a level set reads its means channels-last: no copy either way)
  std::vector<int64_t> out_shape(shape.begin(), shape.end());
  out_shape.push_back(values.size(1) + 1);
  auto out = torch::zeros(out_shape, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "splat", [&] {
    auto fn = quadratic ? pick<scalar_t, SplatQuadraticKernel>(d, values.size(1)) : pick<scalar_t, SplatKernel>(d, values.size(1));
    fn(x.data_ptr<scalar_t>(), values.data_ptr<scalar_t>(), x.size(0), values.size(1), static_cast<scalar_t>(dx),
       offset.data(), L, out.data_ptr<scalar_t>());
    if (means) out = weighted_means<scalar_t>(out, values.size(1));
  });
  return means ? out : out.movedim(-1, 0);
}

// Multilinear interpolation of fields (C, *shape) at x (N, d) metres: (C, N).
torch::Tensor sample(torch::Tensor fields, torch::Tensor x, double dx, std::vector<double> offset) {
  const int64_t d = fields.dim() - 1;
  TORCH_CHECK(d == 2 || d == 3, "2D or 3D lattices");
  TORCH_CHECK(static_cast<int64_t>(offset.size()) == d, "one offset per axis");
  check(x, d);
  x = x.contiguous();
  fields = fields.to(x.scalar_type()).contiguous();
  std::vector<int64_t> shape(fields.sizes().begin() + 1, fields.sizes().end());
  const Lattice L(shape);
  auto out = torch::empty({fields.size(0), x.size(0)}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "sample", [&] {
    auto fn = pick<scalar_t, SampleKernel>(d, fields.size(0));
    fn(fields.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(), x.size(0), fields.size(0), static_cast<scalar_t>(dx),
       offset.data(), L, out.data_ptr<scalar_t>(), 1, 0);
  });
  return out;
}

// sim/transfer.py's g2p: face stacks faces[a] (C, *face_shape(a)) at x (N, d) metres, with
// offsets[a] the face lattice's offsets: (C, N, d), each component written in place (no stack).
torch::Tensor sample_faces(std::vector<torch::Tensor> faces, torch::Tensor x, double dx,
                           std::vector<std::vector<double>> offsets) {
  const int64_t d = static_cast<int64_t>(faces.size());
  TORCH_CHECK(d == 2 || d == 3, "2D or 3D lattices");
  TORCH_CHECK(static_cast<int64_t>(offsets.size()) == d, "one offset list per face lattice");
  check(x, d);
  x = x.contiguous();
  const int64_t C = faces[0].size(0);
  auto out = torch::empty({C, x.size(0), d}, x.options());
  for (int64_t a = 0; a < d; ++a) {
    TORCH_CHECK(faces[a].dim() == d + 1 && faces[a].size(0) == C, "face stacks (C, *shape) of one C");
    auto f = faces[a].to(x.scalar_type()).contiguous();
    std::vector<int64_t> shape(f.sizes().begin() + 1, f.sizes().end());
    const Lattice L(shape);
    AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "sample_faces", [&] {
      auto fn = pick<scalar_t, SampleKernel>(d, C);
      fn(f.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(), x.size(0), C, static_cast<scalar_t>(dx),
         offsets[a].data(), L, out.data_ptr<scalar_t>(), d, a);
    });
  }
  return out;
}

// sim/extrapolate.py's extrapolate: field (B, *shape) with valid (*shape) bool, ``layers`` passes
// (negative: until nothing is added). Returns the field (invalid samples left unreached are 0) and
// the grown mask. ``in_place``: the result is written into ``field`` (contiguous), which saves
// allocating and writing a copy of the whole lattice.
std::vector<torch::Tensor> extrapolate(torch::Tensor field, torch::Tensor valid, int64_t layers, bool in_place) {
  TORCH_CHECK(field.device().is_cpu() && valid.device().is_cpu(), "native extrapolation takes CPU tensors");
  TORCH_CHECK(valid.scalar_type() == torch::kBool, "valid must be bool");
  const int64_t d = valid.dim();
  TORCH_CHECK(d >= 1 && d <= 3 && field.dim() == d + 1 && field.sizes().slice(1) == valid.sizes(),
              "field (B, *shape) over a 1D to 3D mask of that shape");
  TORCH_CHECK(!in_place || field.is_contiguous(), "in-place extrapolation takes a contiguous field");
  std::vector<int64_t> shape(valid.sizes().begin(), valid.sizes().end());
  const Lattice L(shape);
  auto v = valid.contiguous().clone();
  auto src = field.contiguous();
  auto f = in_place ? field : torch::empty_like(src);
  int64_t n = layers;
  if (n < 0) n = 2 * *std::max_element(shape.begin(), shape.end());
  const int64_t B = f.size(0);
  AT_DISPATCH_FLOATING_TYPES(f.scalar_type(), "extrapolate", [&] {
    Extrapolation<scalar_t> ex(f.data_ptr<scalar_t>(), v.data_ptr<bool>(), B, L);
    std::vector<int64_t> last = ex.first_layer(src.data_ptr<scalar_t>(), n > 0);
    for (int64_t layer = 1; layer < n && !last.empty(); ++layer) last = ex.next_layer(last);
  });
  return {f, v};
}

// sim/levelset.py's fill_enclosed_air: phi (*shape) with the splat's weight sums (phi's dtype) and the
// solid cells; an air cell (phi >= 0, not solid) with particles and no air axis neighbour in the
// lattice, or (``has_full``) with weights >= full, takes -max(|phi|, tiny). The same comparisons and values
// as the eager path: bit for bit it, in one pass instead of a dozen over the grid.
torch::Tensor fill_enclosed_air(torch::Tensor phi, torch::Tensor weights, torch::Tensor solid, bool has_full,
                                double full) {
  TORCH_CHECK(phi.device().is_cpu() && weights.device().is_cpu() && solid.device().is_cpu(), "CPU tensors");
  TORCH_CHECK(solid.scalar_type() == torch::kBool, "solid must be bool");
  TORCH_CHECK(weights.scalar_type() == phi.scalar_type(), "weights in phi's dtype");
  TORCH_CHECK(phi.dim() >= 1 && phi.dim() <= 3 && phi.sizes() == weights.sizes() && phi.sizes() == solid.sizes(),
              "phi, weights and solid: one 1D to 3D shape");
  phi = phi.contiguous();
  weights = weights.contiguous();
  solid = solid.contiguous();
  const Lattice3 L{Lattice(phi)};
  auto out = torch::empty_like(phi);
  AT_DISPATCH_FLOATING_TYPES(phi.scalar_type(), "fill_enclosed_air", [&] {
    const scalar_t* p = phi.data_ptr<scalar_t>();
    const scalar_t* w = weights.data_ptr<scalar_t>();
    const bool* sol = solid.data_ptr<bool>();
    scalar_t* o = out.data_ptr<scalar_t>();
    const scalar_t tiny = std::numeric_limits<scalar_t>::min();
    const scalar_t cap = static_cast<scalar_t>(full);
    auto air = [&](int64_t at) { return p[at] >= 0 && !sol[at]; };
    at::parallel_for(0, L.n[0] * L.n[1], 64, [&](int64_t lo, int64_t hi) {
      for (int64_t row = lo; row < hi; ++row) {
        const int64_t c0[2] = {row / L.n[1], row % L.n[1]};
        for (int64_t k = 0; k < L.n[2]; ++k) {
          const int64_t at = row * L.n[2] + k;
          bool hole = false;
          if (air(at)) {
            hole = has_full && w[at] >= cap;
            if (!hole && w[at] > 0) {
              const int64_t c[3] = {c0[0], c0[1], k};
              bool touches = false;
              for (int a = 0; a < 3 && !touches; ++a)
                touches = (c[a] > 0 && air(at - L.st[a])) || (c[a] + 1 < L.n[a] && air(at + L.st[a]));
              hole = !touches;
            }
          }
          o[at] = hole ? -std::max(std::abs(p[at]), tiny) : p[at];
        }
      }
    });
  });
  return out;
}

// ------------------------------------------------------------------ Poisson operator (sim/pressure.py)
// The matrix-free operator of one multigrid level: per cell the diagonal and, per axis, the coupling
// up[a] to the +a neighbour (the coupling to the -a neighbour is up[a] of that neighbour; zero at the
// lattice's ends). The lattice is padded to 3D with leading one-sample axes, which have no couplings.
template <typename T>
struct Poisson : Lattice3 {
  const T* up[3];
  Poisson(const std::vector<torch::Tensor>& couplings, const Lattice& L) : Lattice3(L) {
    for (int a = 0; a < 3; ++a) up[a] = a < lead ? nullptr : couplings[a - lead].data_ptr<T>();
  }
  // Σ_j c_ij p_j summed as the eager path does: per axis (c_up·p_hi + c_down·p_lo), the axes in order.
  inline T neighbours(const T* p, int64_t at, int64_t i, int64_t j, int64_t k) const {
    const int64_t c[3] = {i, j, k};
    T s = 0;
    for (int a = 0; a < 3; ++a) {
      if (!up[a]) continue;
      const T hi = c[a] + 1 < n[a] ? up[a][at] * p[at + st[a]] : T(0);
      const T lo = c[a] > 0 ? up[a][at - st[a]] * p[at - st[a]] : T(0);
      s += hi + lo;
    }
    return s;
  }
  // Rows (i, j) of the padded lattice in parallel, small levels serially.
  template <typename F>
  void rows(F&& body) const {
    const int64_t grain = std::max<int64_t>(1, 16384 / n[2]);
    at::parallel_for(0, n[0] * n[1], grain, [&](int64_t lo, int64_t hi) {
      for (int64_t r = lo; r < hi; ++r) body(r / n[1], r % n[1]);
    });
  }
};

std::vector<torch::Tensor> contiguous_all(std::vector<torch::Tensor> ts) {
  for (auto& t : ts) t = t.contiguous();
  return ts;
}

// A p = diag·p − Σ_j c_ij p_j (sim/pressure.py's Operator.apply).
torch::Tensor poisson_apply(torch::Tensor p, torch::Tensor diag, std::vector<torch::Tensor> up) {
  TORCH_CHECK(p.device().is_cpu() && p.dim() >= 1 && p.dim() <= 3, "a CPU field over a 1D to 3D lattice");
  TORCH_CHECK(static_cast<int64_t>(up.size()) == p.dim(), "one coupling per axis");
  p = p.contiguous();
  diag = diag.to(p.scalar_type()).contiguous();
  up = contiguous_all(up);
  const Lattice L(p);
  auto out = torch::empty_like(p);
  AT_DISPATCH_FLOATING_TYPES(p.scalar_type(), "poisson_apply", [&] {
    const Poisson<scalar_t> A(up, L);
    const scalar_t* pp = p.data_ptr<scalar_t>();
    const scalar_t* dg = diag.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    A.rows([&](int64_t i, int64_t j) {
      for (int64_t k = 0; k < A.n[2]; ++k) {
        const int64_t at = i * A.st[0] + j * A.st[1] + k * A.st[2];
        o[at] = dg[at] * pp[at] - A.neighbours(pp, at, i, j, k);
      }
    });
  });
  return out;
}

// One red–black Gauss–Seidel half-sweep in place: the cells whose index sum has the parity
// ``colour`` take x = (b + Σ_j c_ij x_j) / diag (0 where inv_diag is 0). Their neighbours all have the
// other colour, so the cells of one colour are independent and the sweep is the eager one's.
void poisson_smooth(torch::Tensor x, torch::Tensor b, torch::Tensor inv_diag, std::vector<torch::Tensor> up,
                    int64_t colour) {
  TORCH_CHECK(x.device().is_cpu() && x.is_contiguous(), "x must be a contiguous CPU field");
  TORCH_CHECK(static_cast<int64_t>(up.size()) == x.dim(), "one coupling per axis");
  b = b.to(x.scalar_type()).contiguous();
  inv_diag = inv_diag.to(x.scalar_type()).contiguous();
  up = contiguous_all(up);
  const Lattice L(x);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "poisson_smooth", [&] {
    const Poisson<scalar_t> A(up, L);
    scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* bp = b.data_ptr<scalar_t>();
    const scalar_t* inv = inv_diag.data_ptr<scalar_t>();
    A.rows([&](int64_t i, int64_t j) {
      for (int64_t k = (i + j + colour) & 1; k < A.n[2]; k += 2) {
        const int64_t at = i * A.st[0] + j * A.st[1] + k * A.st[2];
        xp[at] = xp[at] + ((bp[at] + A.neighbours(xp, at, i, j, k)) * inv[at] - xp[at]);
      }
    });
  });
}

// ------------------------------------------------------------------ the Poisson matrix on a list of cells (sim/cells.py)
// Σ_k c[i,k]·p[nb[i,k]] over cell i's 2d neighbour slots, in slot order; a slot holding m (no neighbour)
// has c = 0 and is skipped.
template <typename scalar_t>
static inline scalar_t cell_sum(const scalar_t* p, const int64_t* nb, const scalar_t* c, int64_t i, int64_t slots,
                                int64_t m) {
  scalar_t s = 0;
  for (int64_t k = 0; k < slots; ++k) {
    const int64_t j = nb[i * slots + k];
    if (j < m) s += c[i * slots + k] * p[j];
  }
  return s;
}

static void check_cells(const torch::Tensor& p, const torch::Tensor& nb, const torch::Tensor& c) {
  TORCH_CHECK(p.device().is_cpu() && p.dim() == 1, "a CPU vector over the cells");
  TORCH_CHECK(nb.dim() == 2 && nb.size(0) == p.size(0) && nb.scalar_type() == torch::kLong, "(M, 2d) int64 neighbours");
  TORCH_CHECK(c.sizes() == nb.sizes(), "one coupling per neighbour slot");
}

// A p = diag·p − Σ_j c_ij p_j (sim/cells.py's CellOperator.apply).
torch::Tensor cell_apply(torch::Tensor p, torch::Tensor diag, torch::Tensor nb, torch::Tensor c) {
  check_cells(p, nb, c);
  TORCH_CHECK(diag.numel() == p.size(0), "one diagonal entry per cell");
  p = p.contiguous();
  diag = diag.to(p.scalar_type()).contiguous();
  nb = nb.contiguous();
  c = c.to(p.scalar_type()).contiguous();
  auto out = torch::empty_like(p);
  const int64_t m = p.size(0), slots = nb.size(1);
  AT_DISPATCH_FLOATING_TYPES(p.scalar_type(), "cell_apply", [&] {
    const scalar_t* pp = p.data_ptr<scalar_t>();
    const scalar_t* dg = diag.data_ptr<scalar_t>();
    const scalar_t* cp = c.data_ptr<scalar_t>();
    const int64_t* np = nb.data_ptr<int64_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    at::parallel_for(0, m, 4096, [&](int64_t lo, int64_t hi) {
      for (int64_t i = lo; i < hi; ++i) o[i] = dg[i] * pp[i] - cell_sum(pp, np, cp, i, slots, m);
    });
  });
  return out;
}

// One red–black half-sweep in place: the cells ``rows`` (all of one colour, so no two are neighbours)
// take x = (b + Σ_j c_ij x_j) · inv_diag.
void cell_smooth(torch::Tensor x, torch::Tensor b, torch::Tensor inv_diag, torch::Tensor nb, torch::Tensor c,
                 torch::Tensor rows) {
  check_cells(x, nb, c);
  TORCH_CHECK(x.is_contiguous(), "x must be contiguous");
  TORCH_CHECK(rows.dim() == 1 && rows.scalar_type() == torch::kLong, "(R,) int64 rows");
  TORCH_CHECK(b.numel() == x.size(0) && inv_diag.numel() == x.size(0), "b and inv_diag: one entry per cell");
  TORCH_CHECK(rows.numel() == 0 || (rows.min().item<int64_t>() >= 0 && rows.max().item<int64_t>() < x.size(0)),
              "a row outside the cells");
  b = b.to(x.scalar_type()).contiguous();
  inv_diag = inv_diag.to(x.scalar_type()).contiguous();
  nb = nb.contiguous();
  c = c.to(x.scalar_type()).contiguous();
  rows = rows.contiguous();
  const int64_t m = x.size(0), slots = nb.size(1);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "cell_smooth", [&] {
    scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* bp = b.data_ptr<scalar_t>();
    const scalar_t* inv = inv_diag.data_ptr<scalar_t>();
    const scalar_t* cp = c.data_ptr<scalar_t>();
    const int64_t* np = nb.data_ptr<int64_t>();
    const int64_t* rp = rows.data_ptr<int64_t>();
    at::parallel_for(0, rows.size(0), 4096, [&](int64_t lo, int64_t hi) {
      for (int64_t r = lo; r < hi; ++r) {
        const int64_t i = rp[r];
        xp[i] = (bp[i] + cell_sum(xp, np, cp, i, slots, m)) * inv[i];
      }
    });
  });
}

// ------------------------------------------------------------------ cell lookups (sim/grid.py)
// field (a cell field over the lattice of field's shape, row-major) at the cell holding each point of
// x (N, d) metres: (N,) of field's dtype. The cell is sim.grid.Grid.cell_of's: floor(x / dx) per axis
// (a division, as the eager path divides), clamped to [0, n - 1]; a coordinate that is not finite
// reads cell 0 along its axis (the eager path's float-to-integer conversion is the machine's: NaN
// and -inf land there everywhere, +inf on x86 only).
// One pass instead of five N x d integer tensors (2 s of a 10.7M-particle sub-step).
torch::Tensor cell_values(torch::Tensor field, torch::Tensor x, double dx) {
  const int64_t d = field.dim();
  TORCH_CHECK(d == 2 || d == 3, "2D or 3D cell fields");
  check(x, d);
  TORCH_CHECK(field.device().is_cpu(), "a CPU cell field");
  x = x.contiguous();
  field = field.contiguous();
  auto out = torch::empty({x.size(0)}, field.options());
  int64_t n[3] = {1, 1, 1};
  for (int64_t a = 0; a < d; ++a) n[a] = field.size(a);
  const int64_t N = x.size(0);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "cell_values", [&] {
    using T = scalar_t;
    const T* xp = x.data_ptr<T>();
    const T h = static_cast<T>(dx);
    AT_DISPATCH_ALL_TYPES_AND(at::kBool, field.scalar_type(), "cell_values_field", [&] {
      const scalar_t* f = field.data_ptr<scalar_t>();
      scalar_t* o = out.data_ptr<scalar_t>();
      at::parallel_for(0, N, 16384, [&](int64_t lo, int64_t hi) {
        for (int64_t p = lo; p < hi; ++p) {
          int64_t flat = 0;
          for (int64_t a = 0; a < d; ++a) {
            const T q = std::floor(xp[p * d + a] / h);
            int64_t i = 0;
            if (std::isfinite(q) && q > 0) i = q >= static_cast<T>(n[a] - 1) ? n[a] - 1 : static_cast<int64_t>(q);
            flat = flat * n[a] + i;
          }
          o[p] = f[flat];
        }
      });
    });
  });
  return out;
}

// ------------------------------------------------------------------ multigrid transfers (sim/pressure.py)
// Sum over each block of 2^d children (zero past the lattice's end): sim/pressure.py's restrict.
torch::Tensor restrict_sum(torch::Tensor r) {
  TORCH_CHECK(r.device().is_cpu() && r.dim() >= 1 && r.dim() <= 3, "a CPU field over a 1D to 3D lattice");
  r = r.contiguous();
  const Lattice3 f{Lattice(r)};
  const int lead = f.lead;
  std::vector<int64_t> shape;
  for (int64_t a = 0; a < r.dim(); ++a) shape.push_back((r.size(a) + 1) / 2);
  auto out = torch::empty(shape, r.options());
  const int64_t mc[3] = {(f.n[0] + 1) / 2, (f.n[1] + 1) / 2, (f.n[2] + 1) / 2};   // a padded axis's 1 stays 1
  AT_DISPATCH_FLOATING_TYPES(r.scalar_type(), "restrict", [&] {
    const scalar_t* rp = r.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    at::parallel_for(0, mc[0] * mc[1], std::max<int64_t>(1, 4096 / mc[2]), [&](int64_t lo, int64_t hi) {
      for (int64_t row = lo; row < hi; ++row) {
        const int64_t I = row / mc[1], J = row % mc[1];
        for (int64_t K = 0; K < mc[2]; ++K) {
          // the eager path's order: the first child, then each next one (a child past the end adds
          // 0, as the eager path's padding does, which turns a -0 sum into +0 there too)
          scalar_t acc = rp[((2 * I) * f.n[1] + (lead > 1 ? 0 : 2 * J)) * f.n[2] + 2 * K];
          for (int c = 1; c < 8; ++c) {
            const int i = c >> 2, j = (c >> 1) & 1, k = c & 1;
            if ((lead > 0 && i) || (lead > 1 && j)) continue;     // no such child on a padded axis
            const int64_t a0 = 2 * I + i, a1 = 2 * J + j, a2 = 2 * K + k;
            acc += a0 < f.n[0] && a1 < f.n[1] && a2 < f.n[2] ? rp[(a0 * f.n[1] + a1) * f.n[2] + a2] : scalar_t(0);
          }
          o[(I * mc[1] + J) * mc[2] + K] = acc;
        }
      }
    });
  });
  return out;
}

// x + omega * (xc prolonged by piecewise-constant injection onto x's lattice): the V-cycle's
// coarse correction (sim/pressure.py's prolong), in one pass.
torch::Tensor prolong_add(torch::Tensor x, torch::Tensor xc, double omega) {
  TORCH_CHECK(x.device().is_cpu() && x.dim() >= 1 && x.dim() <= 3 && xc.dim() == x.dim(), "CPU fields of one dimension");
  x = x.contiguous();
  xc = xc.to(x.scalar_type()).contiguous();
  const Lattice3 f{Lattice(x)}, c{Lattice(xc)};
  const int lead = f.lead;
  auto out = torch::empty_like(x);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "prolong_add", [&] {
    const scalar_t* xp = x.data_ptr<scalar_t>();
    const scalar_t* cp = xc.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    const scalar_t w = static_cast<scalar_t>(omega);
    at::parallel_for(0, f.n[0] * f.n[1], std::max<int64_t>(1, 4096 / f.n[2]), [&](int64_t lo, int64_t hi) {
      for (int64_t row = lo; row < hi; ++row) {
        const int64_t i = row / f.n[1], j = row % f.n[1];
        const int64_t ci = lead > 0 ? 0 : i / 2, cj = lead > 1 ? 0 : j / 2;
        const scalar_t* crow = cp + (ci * c.n[1] + cj) * c.n[2];
        const int64_t at = row * f.n[2];
        for (int64_t k = 0; k < f.n[2]; ++k) o[at + k] = xp[at + k] + w * crow[k / 2];
      }
    });
  });
  return out;
}

namespace {
// f(std::integral_constant<int, D>) for d = D = 2 or 3: the dimension of the RK4 and map kernels as a template argument.
template <typename F>
void with_dim(int64_t d, F&& f) {
  if (d == 2) f(std::integral_constant<int, 2>{}); else f(std::integral_constant<int, 3>{});
}

std::vector<torch::Tensor> same_type(std::vector<torch::Tensor> ts, const torch::Tensor& like) {
  for (auto& t : ts) t = t.to(like.scalar_type()).contiguous();
  return ts;
}
}  // namespace

// liquidctl.deform.integrate on the native transfers: x (N, d) metres through face velocities u[a]
// (*face_shape(a), metres per unit time) at offsets[a], ``steps`` RK4 steps of dt.
torch::Tensor integrate_faces(std::vector<torch::Tensor> u, torch::Tensor x, double dx,
                              std::vector<std::vector<double>> offsets, int64_t steps, double dt) {
  const int64_t d = static_cast<int64_t>(u.size());
  TORCH_CHECK(d == 2 || d == 3, "2D or 3D lattices");
  TORCH_CHECK(static_cast<int64_t>(offsets.size()) == d, "one offset list per face lattice");
  check(x, d);
  x = x.contiguous();
  std::vector<Lattice> L;
  for (auto& ua : u) {
    TORCH_CHECK(ua.dim() == d, "one face lattice per axis");
    ua = ua.to(x.scalar_type()).contiguous();
    L.emplace_back(ua);
  }
  auto out = torch::empty_like(x);
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "integrate_faces", [&] {
    using T = scalar_t;
    with_dim(d, [&](auto dim) {
      constexpr int D = decltype(dim)::value;
      FaceVelocity<T, D> V;
      V.inv = 1 / static_cast<T>(dx);
      for (int a = 0; a < D; ++a) {
        V.f[a] = u[a].data_ptr<T>();
        V.L[a] = &L[a];
        for (int b = 0; b < D; ++b) V.off[a][b] = static_cast<T>(offsets[a][b]);
      }
      rk4_kernel<T, D>(V, x.data_ptr<T>(), x.size(0), steps, static_cast<T>(0.5 * dt), static_cast<T>(dt),
                       static_cast<T>(dt / 6), out.data_ptr<T>());
    });
  });
  return out;
}


// The fractional indices (P, d) and cells (row-major flat index, (P,)) of x[rows] (x (N, d) metres; no
// rows: every point) in the rectilinear lattice of node coordinates coords[a] (cells of h metres).
std::vector<torch::Tensor> lattice_index(torch::Tensor x, c10::optional<torch::Tensor> rows_, std::vector<torch::Tensor> coords,
                                         double h) {
  const int64_t d = static_cast<int64_t>(coords.size());
  TORCH_CHECK(d == 2 || d == 3, "2D or 3D lattices");
  check(x, d);
  x = x.contiguous();
  torch::Tensor rows;
  if (rows_.has_value()) rows = rows_->to(torch::kLong).contiguous();
  coords = same_type(coords, x);
  const int64_t P = rows.defined() ? rows.numel() : x.size(0);
  auto si = torch::empty({P, d}, x.options());
  auto flat = torch::empty({P}, x.options().dtype(torch::kLong));
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "lattice_index", [&] {
    using T = scalar_t;
    const int64_t* r = rows.defined() ? rows.data_ptr<int64_t>() : nullptr;
    with_dim(d, [&](auto dim) {
      constexpr int D = decltype(dim)::value;
      lattice_index_kernel<T, D>(x.data_ptr<T>(), r, P, Rectilinear<T, D>(coords), static_cast<T>(h), si.data_ptr<T>(),
                                 flat.data_ptr<int64_t>());
    });
  });
  return {si, flat};
}

// map_take_kernel: writes y[rows taken] in place (y (N, d) contiguous) and returns the rows left.
// si (P, d) and flat (P,): lattice_index of x[rows]; worst[a] (*cells) per axis, ok (*cells) bool or
// none, disp (d, *nodes) cells.
torch::Tensor map_take(torch::Tensor x, torch::Tensor y, torch::Tensor rows, torch::Tensor si, torch::Tensor flat,
                       double h, std::vector<torch::Tensor> worst, c10::optional<torch::Tensor> ok_, torch::Tensor disp,
                       double tol) {
  const int64_t d = disp.dim() - 1;
  TORCH_CHECK(d == 2 || d == 3, "2D or 3D lattices");
  check(x, d);
  TORCH_CHECK(y.is_contiguous() && y.sizes() == x.sizes() && y.scalar_type() == x.scalar_type(), "y: x's contiguous twin");
  TORCH_CHECK(disp.size(0) == d, "displacements (d, *nodes)");
  x = x.contiguous();
  rows = rows.to(torch::kLong).contiguous();
  const int64_t P = rows.numel();
  si = si.to(x.scalar_type()).contiguous();
  flat = flat.to(torch::kLong).contiguous();
  TORCH_CHECK(si.dim() == 2 && si.size(0) == P && si.size(1) == d && flat.numel() == P, "si (P, d) and flat (P,)");
  worst = same_type(worst, x);
  disp = disp.to(x.scalar_type()).contiguous();
  int64_t cells = 1;
  for (int64_t a = 0; a < d; ++a) cells *= disp.size(a + 1) - 1;
  TORCH_CHECK(static_cast<int64_t>(worst.size()) == d, "a bound per axis");
  for (const auto& w : worst) TORCH_CHECK(w.numel() == cells, "a bound per cell and axis");
  torch::Tensor ok;
  if (ok_.has_value()) {
    ok = ok_->to(torch::kBool).contiguous();
    TORCH_CHECK(ok.numel() == cells, "ok: one flag per cell");
  }
  const Lattice L(std::vector<int64_t>(disp.sizes().begin() + 1, disp.sizes().end()));
  auto left = torch::empty({P}, rows.options());
  int64_t n = 0;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "map_take", [&] {
    using T = scalar_t;
    std::vector<const T*> w;
    for (const auto& t : worst) w.push_back(t.data_ptr<T>());
    const bool* okp = ok.defined() ? ok.data_ptr<bool>() : nullptr;
    with_dim(d, [&](auto dim) {
      constexpr int D = decltype(dim)::value;
      n = map_take_kernel<T, D>(x.data_ptr<T>(), y.data_ptr<T>(), rows.data_ptr<int64_t>(), si.data_ptr<T>(),
                                flat.data_ptr<int64_t>(), P, static_cast<T>(h), w.data(), okp, disp.data_ptr<T>(), L,
                                static_cast<T>(tol), left.data_ptr<int64_t>());
    });
  });
  return left.narrow(0, 0, n);
}

// ------------------------------------------------------------------ CSG signed distance (sim/solids.py)
// A solid's R-function CSG tree (sim/solids.py's Shape, §6) as a postfix program evaluated per point
// with a small stack: ops (K, 3) int64 rows (code, first parameter, count), parameters in the points'
// dtype. Eager torch makes a few dozen passes over memory per shape (and, on the few hundred points
// an edit's Jacobian asks about at a time, pays each op's fixed cost); here each point is one pass
// in registers. The arithmetic is sim/solids.py's, in the same order, so the two agree to rounding.
namespace {
enum CsgOp : int64_t {
  kBox = 0,          // params: centre[D], half extent[D]
  kSphere = 1,       // centre[D], radius
  kCylinder = 2,     // centre[D], radius, half height, has height (1/0); count: the axis
  kHalfspace = 3,    // unit normal[D], point[D]
  kWalls = 4,        // the domain's size[D]: the distance to its nearest face, positive inside
  kUnion = 5,        // pops count values, folds them in order; params: -2(1 + alpha), 1/(1 + alpha)
  kIntersection = 6,
  kDifference = 7,   // the first value intersected with the negation of each later one
  kPose = 8,         // pushes the point's body coordinates (x - c - s) R + c: params R[D*D], c[D], s[D]
  kUnpose = 9,       // pops the body coordinates
  kField = 10,       // pushes fields[count][p], a value given per point
};
constexpr int kCsgStack = 64;        // sim/solids.py combines as it goes: the depth is the tree's height
constexpr int kCsgPoses = 4;

// The R-function of §6 on a and b: (a + b -+ sqrt((a + b)^2 - 2(1 + alpha)ab)) / (1 + alpha), union -, intersection +.
template <typename T>
inline T r_function(T a, T b, T k, T inv, bool intersection) {
  const T s = a + b;
  T disc = s * s + k * a * b;
  if (disc < T(0)) disc = T(0);
  const T r = std::sqrt(disc);
  return (intersection ? s + r : s - r) * inv;
}

template <typename T>
inline T box_distance(const T* q, int n) {
  T outside = T(0), largest = q[0];
  for (int i = 0; i < n; ++i) {
    const T c = q[i] < T(0) ? T(0) : q[i];      // a NaN stays NaN, as in the eager clamp
    outside += c * c;
    if (q[i] > largest) largest = q[i];
  }
  return std::sqrt(outside) + (largest < T(0) ? largest : T(0));
}

// The parameters op ``code`` reads in d dimensions.
int64_t csg_params(int64_t code, int64_t d) {
  switch (code) {
    case kBox: case kHalfspace: return 2 * d;
    case kSphere: return d + 1;
    case kCylinder: return d + 3;
    case kWalls: return d;
    case kUnion: case kIntersection: case kDifference: return 2;
    case kPose: return d * d + 2 * d;
    default: return 0;
  }
}

// The number of values a program leaves; throws if it would read past its parameters or its fields, or
// underflow or overflow its stacks.
int64_t csg_check(const int64_t* ops, int64_t K, int64_t n_params, int64_t n_fields, int64_t d) {
  int64_t depth = 0, poses = 0;
  for (int64_t k = 0; k < K; ++k) {
    const int64_t code = ops[3 * k], off = ops[3 * k + 1], count = ops[3 * k + 2];
    TORCH_CHECK(off >= 0 && off + csg_params(code, d) <= n_params, "csg: op ", k, " reads past the parameters");
    switch (code) {
      case kBox: case kSphere: case kCylinder: case kHalfspace: case kWalls:
        if (code == kCylinder) TORCH_CHECK(count >= 0 && count < d, "csg: cylinder axis");
        ++depth; break;
      case kField:
        TORCH_CHECK(count >= 0 && count < n_fields, "csg: no such field");
        ++depth; break;
      case kUnion: case kIntersection: case kDifference:
        TORCH_CHECK(count >= 1 && count <= depth, "csg: combine of more values than the stack holds");
        depth -= count - 1; break;
      case kPose:
        TORCH_CHECK(++poses < kCsgPoses, "csg: poses nested too deep"); break;
      case kUnpose:
        TORCH_CHECK(--poses >= 0, "csg: unpose without a pose"); break;
      default:
        TORCH_CHECK(false, "csg: unknown op ", code);
    }
    TORCH_CHECK(depth <= kCsgStack, "csg: program too deep");
  }
  TORCH_CHECK(poses == 0, "csg: pose left open");
  return depth;
}

template <typename T, int D>
void csg_kernel(const T* x, int64_t N, const int64_t* ops, int64_t K, const T* prm, const T* fields, T* out) {
  at::parallel_for(0, N, 2048, [&](int64_t lo, int64_t hi) {
    T vals[kCsgStack];
    T pts[kCsgPoses][D];
    for (int64_t p = lo; p < hi; ++p) {
      int top = 0, pose = 0;
      for (int a = 0; a < D; ++a) pts[0][a] = x[p * D + a];
      for (int64_t k = 0; k < K; ++k) {
        const int64_t code = ops[3 * k], count = ops[3 * k + 2];
        const T* q = prm + ops[3 * k + 1];
        const T* y = pts[pose];
        switch (code) {
          case kBox: {
            T e[D];
            for (int a = 0; a < D; ++a) e[a] = std::abs(y[a] - q[a]) - q[D + a];
            vals[top++] = box_distance(e, D);
            break;
          }
          case kSphere: {
            T s = T(0);
            for (int a = 0; a < D; ++a) { const T r = y[a] - q[a]; s += r * r; }
            vals[top++] = std::sqrt(s) - q[D];
            break;
          }
          case kCylinder: {
            T s = T(0);
            for (int a = 0; a < D; ++a) if (a != count) { const T r = y[a] - q[a]; s += r * r; }
            const T radial = std::sqrt(s) - q[D];
            if (q[D + 2] != T(0)) {
              const T e[2] = {radial, std::abs(y[count] - q[count]) - q[D + 1]};
              vals[top++] = box_distance(e, 2);
            } else {
              vals[top++] = radial;
            }
            break;
          }
          case kHalfspace: {
            T s = T(0);
            for (int a = 0; a < D; ++a) s += (y[a] - q[D + a]) * q[a];
            vals[top++] = s;
            break;
          }
          case kWalls: {
            T m = std::numeric_limits<T>::infinity();
            for (int a = 0; a < D; ++a) {
              const T w = std::min(y[a], q[a] - y[a]);
              if (w < m || std::isnan(w)) m = w;
            }
            vals[top++] = m;
            break;
          }
          case kField:
            vals[top++] = fields[count * N + p];
            break;
          case kUnion: case kIntersection: case kDifference: {
            const int first = top - static_cast<int>(count);
            T acc = vals[first];
            for (int i = first + 1; i < top; ++i)
              acc = r_function(acc, code == kDifference ? -vals[i] : vals[i], q[0], q[1], code != kUnion);
            vals[first] = acc;
            top = first + 1;
            break;
          }
          case kPose: {
            T z[D];
            for (int a = 0; a < D; ++a) z[a] = (y[a] - q[D * D + a]) - q[D * D + D + a];
            T* b = pts[pose + 1];
            for (int j = 0; j < D; ++j) {
              T s = T(0);
              for (int i = 0; i < D; ++i) s += z[i] * q[i * D + j];
              b[j] = s + q[D * D + j];
            }
            ++pose;
            break;
          }
          case kUnpose:
            --pose;
            break;
        }
      }
      for (int i = 0; i < top; ++i) out[i * N + p] = vals[i];
    }
  });
}
}  // namespace

// The signed distance of a CSG program at points x (N, d) metres: (values it leaves, N), metres.
// fields (F, N) in x's dtype: per-point values the program's kField ops read (may be empty).
torch::Tensor csg(torch::Tensor x, torch::Tensor ops, torch::Tensor params, torch::Tensor fields) {
  const int64_t d = x.size(1);
  TORCH_CHECK(d == 2 || d == 3, "csg: 2D or 3D points");
  check(x, d);
  x = x.contiguous();
  ops = ops.to(torch::kInt64).contiguous();
  TORCH_CHECK(ops.dim() == 2 && ops.size(1) == 3, "csg: ops must be (K, 3)");
  params = params.to(x.scalar_type()).contiguous();
  fields = fields.to(x.scalar_type()).contiguous();
  const int64_t N = x.size(0);
  TORCH_CHECK(fields.dim() == 2 && fields.size(1) == N, "csg: fields must be (F, N)");
  const int64_t n_fields = fields.size(0);
  const int64_t n_out = csg_check(ops.data_ptr<int64_t>(), ops.size(0), params.numel(), n_fields, d);
  auto out = torch::empty({n_out, N}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "csg", [&] {
    using T = scalar_t;
    with_dim(d, [&](auto dim) {
      constexpr int D = decltype(dim)::value;
      csg_kernel<T, D>(x.data_ptr<T>(), N, ops.data_ptr<int64_t>(), ops.size(0), params.data_ptr<T>(),
                       fields.numel() ? fields.data_ptr<T>() : nullptr, out.data_ptr<T>());
    });
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("splat", &splat, "multilinear splat of values and weights onto a lattice");
  m.def("sample", &sample, "multilinear interpolation of lattice fields at points");
  m.def("sample_faces", &sample_faces, "multilinear interpolation of each face lattice's stack at points, (C, N, d)");
  m.def("extrapolate", &extrapolate, "layered extrapolation of lattice fields into invalid samples");
  m.def("poisson_apply", &poisson_apply, "the Poisson operator of one multigrid level applied to a cell field");
  m.def("poisson_smooth", &poisson_smooth, "one red-black Gauss-Seidel half-sweep in place");
  m.def("cell_apply", &cell_apply, "the Poisson operator of one level of listed cells applied to a vector");
  m.def("cell_smooth", &cell_smooth, "one red-black Gauss-Seidel half-sweep in place on listed cells");
  m.def("fill_enclosed_air", &fill_enclosed_air, "air cells with particles and no air neighbour made liquid");
  m.def("cell_values", &cell_values, "a cell field at the cell holding each point");
  m.def("restrict_sum", &restrict_sum, "sum over blocks of 2^d children: the multigrid's restriction");
  m.def("integrate_faces", &integrate_faces, "RK4 of points through a MAC velocity's face lattices");
  m.def("lattice_index", &lattice_index, "fractional indices and cells of points in a rectilinear lattice");
  m.def("map_take", &map_take, "points mapped through a node displacement lattice where its error bound allows");
  m.def("csg", &csg, "signed distance of a postfix CSG program at points, (values it leaves, N)");
  m.def("prolong_add", &prolong_add, "x + omega * the piecewise-constant prolongation of a coarse field");
}
