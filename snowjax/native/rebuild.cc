// The contact table's rebuild as one XLA FFI custom call (CPU): a cell list, the owned and
// reverse slots of every row, and where each new slot's history sits in the old table.
//
// A flowing disk's pairs with the ground disks (those without rows) are listed within the
// ground skin, from cells of their own along x.
//
// A pair bonded in the old table stays listed whatever its distance (its second entry, taken
// only beyond the cutoff, where the cell search does not list it).
//
// The same table as snowjax.table._build, bit for bit (it only compares and copies values;
// the cell indices and distances are computed in the order that _build computes them), and
// the same slot-to-slot map as snowjax.table.remap_table_history. tests/test_native.py
// checks both against the XLA build.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Grid {
  int64_t n_cx, n_cy, cap, n_gx;
  double cell_x, cell_y, y_offset, length, skin, ground_skin, ground_cell_x;
};

// float -> int32 as XLA converts it (NaN -> 0, saturating), after a floor
template <typename T>
int32_t floor_index(T v) {
  v = std::floor(v);
  if (!(v == v)) return 0;
  if (v <= T(-2147483648.0)) return INT32_MIN;
  if (v >= T(2147483647.0)) return INT32_MAX;
  return int32_t(v);
}

int32_t floor_mod(int32_t a, int32_t b) {  // Python's a % b (jnp.remainder of integers)
  const int32_t m = a % b;
  return (m != 0 && ((m < 0) != (b < 0))) ? m + b : m;
}

// Row i's slots, ascending disk index: the first k of `list` (in any order), padding n. Each
// entry goes to its rank, as a stable sort would place it (branch-free: a row lists a handful
// of disks, and the compares of a sort would mispredict).
void fill_row(const int32_t* list, int64_t size, int64_t k, int64_t R, int64_t i, int32_t n,
              int32_t* out, bool* over) {
  if (size > k) *over = true;
  for (int64_t s = 0; s < k; ++s) out[s * R + i] = n;
  for (int64_t a = 0; a < size; ++a) {
    const int32_t v = list[a];
    int64_t rank = 0;
    for (int64_t b = 0; b < size; ++b) rank += (list[b] < v) | ((list[b] == v) & (b < a));
    if (rank < k) out[rank * R + i] = v;
  }
}

constexpr int32_t kChunk = 8;  // candidates per vectorised distance test

template <typename T>
int32_t Rebuild(const Grid& g, int64_t n, int64_t K, int64_t Kr, int64_t Ko, int64_t R,
                const T* pos, const T* rad, const T* mass, const int32_t* mobile,
                const int32_t* old_nbr, const T* old_bond, int32_t bond_lost_bit, int32_t* nbr,
                T* nb_rad, T* nb_mass, bool* nb_mob, int32_t* rev_slot, int32_t* rev_row,
                bool* overflow, int32_t* src) {
  const int32_t n32 = int32_t(n), r32 = int32_t(R);
  const int32_t n_cx = int32_t(g.n_cx), n_cy = int32_t(g.n_cy), cap = int32_t(g.cap);
  const T cell_x = T(g.cell_x), cell_y = T(g.cell_y), y_off = T(g.y_offset), L = T(g.length);
  const T skin = T(g.skin), ground_skin = T(g.ground_skin), gcell_x = T(g.ground_cell_x);
  const int32_t n_gx = int32_t(g.n_gx);
  // --- the cell list of the rowed disks: by cell, ascending index within a cell (a stable
  // sort); the ground disks (no rows) have a list of their own, in cells along x
  const int64_t n_cells = int64_t(n_cx) * n_cy;
  std::vector<int32_t> cx(n), cy(n), start(n_cells + 1, 0), order(n);
  for (int64_t d = 0; d < R; ++d) {
    cx[d] = floor_mod(floor_index(pos[2 * d] / cell_x), n_cx);
    const int32_t y = floor_index((pos[2 * d + 1] + y_off) / cell_y);
    cy[d] = y < 0 ? 0 : (y > n_cy - 1 ? n_cy - 1 : y);
    ++start[int64_t(cy[d]) * n_cx + cx[d] + 1];
  }
  int32_t fullest = 0;
  for (int64_t c = 0; c < n_cells; ++c) {
    fullest = std::max(fullest, start[c + 1]);
    start[c + 1] += start[c];
  }
  {
    std::vector<int32_t> next(start.begin(), start.end() - 1);
    for (int64_t d = 0; d < R; ++d) order[next[int64_t(cy[d]) * n_cx + cx[d]]++] = int32_t(d);
  }
  const int64_t G = n - R;
  std::vector<int32_t> gx(G), g_start(n_gx + 1, 0), g_order(G);
  for (int64_t q = 0; q < G; ++q) {
    gx[q] = floor_mod(floor_index(pos[2 * (R + q)] / gcell_x), n_gx);
    ++g_start[gx[q] + 1];
  }
  for (int32_t c = 0; c < n_gx; ++c) {
    fullest = std::max(fullest, g_start[c + 1]);
    g_start[c + 1] += g_start[c];
  }
  {
    std::vector<int32_t> next(g_start.begin(), g_start.end() - 1);
    for (int64_t q = 0; q < G; ++q) g_order[next[gx[q]]++] = int32_t(R + q);
  }
  // a row this far above every ground disk cannot pair with one: its test is skipped
  T g_top = -std::numeric_limits<T>::infinity(), g_rad = T(0);
  for (int64_t q = 0; q < G; ++q) {
    g_top = std::max(g_top, pos[2 * (R + q) + 1]);
    g_rad = std::max(g_rad, rad[R + q]);
  }
  bool over = fullest > cap;
  // the disks in cell order, structure of arrays: a row's candidates are read contiguously
  // (padded by a chunk of the candidate test, whose lanes past a span's end are masked)
  // (the ground's after the rowed disks', from position R on)
  std::vector<T> sx(n + kChunk, T(0)), sy(n + kChunk, T(0)), sr(n + kChunk, T(0));
  std::vector<int32_t> sj(n + kChunk, -1), smob(n + kChunk, 0);
  for (int64_t p = 0; p < n; ++p) {
    const int32_t d = p < R ? order[p] : g_order[p - R];
    sx[p] = pos[2 * d], sy[p] = pos[2 * d + 1], sr[p] = rad[d], sj[p] = d;
    smob[p] = mobile[d] != 0;
  }
  // the x offsets of the neighbouring cells, each once (sorted({d % n_cx for d in -1, 0, 1}))
  std::vector<int32_t> offsets;
  for (int32_t d : {-1, 0, 1}) offsets.push_back(floor_mod(d, n_cx));
  std::sort(offsets.begin(), offsets.end());
  offsets.erase(std::unique(offsets.begin(), offsets.end()), offsets.end());
  std::vector<int32_t> g_offsets;  // the same for the ground's cells
  for (int32_t d : {-1, 0, 1}) g_offsets.push_back(floor_mod(d, n_gx));
  std::sort(g_offsets.begin(), g_offsets.end());
  g_offsets.erase(std::unique(g_offsets.begin(), g_offsets.end()), g_offsets.end());
  // --- owned and reverse slots of every row (branch-free appends: the distance test is
  // a coin flip that a branch would mispredict)
  // the old table's bonded pairs beyond the cutoff, for each row (the cell search lists those
  // within it). The test is the cell search's, made once per pair: from the other end, dx is
  // -dx exactly and the sum of the radii the same.
  const T quarter_L = T(0.25) * L;  // below it, dx - L round(dx / L) is dx exactly
  std::vector<int32_t> far_row, far_nb;
  for (int64_t s = 0; s < Ko * R; s += R)  // slot s + i is row i's (no division per slot)
    for (int32_t i = 0; i < r32; ++i) {
      const int32_t j = old_nbr[s + i];
      if (j >= n32 || j < 0 || j == i || !(old_bond[s + i] > T(0))) continue;
      if (!((mobile[i] != 0) | (mobile[j] != 0))) continue;
      T ddx = pos[2 * j] - pos[2 * i];
      if (std::abs(ddx) >= quarter_L) ddx = ddx - L * std::nearbyint(ddx / L);
      const T ddy = pos[2 * j + 1] - pos[2 * i + 1];
      const T reach = (rad[i] + rad[j]) + (j >= r32 ? ground_skin : skin);
      if (ddx * ddx + ddy * ddy < reach * reach) continue;
      far_row.push_back(i), far_nb.push_back(j);
      if (j < r32) far_row.push_back(j), far_nb.push_back(i);
    }
  std::vector<int32_t> bonded_start(R + 1, 0), bonded(far_row.size());
  for (const int32_t a : far_row) ++bonded_start[a + 1];
  int32_t most_bonded = 0;
  for (int64_t a = 0; a < R; ++a) {
    most_bonded = std::max(most_bonded, bonded_start[a + 1]);
    bonded_start[a + 1] += bonded_start[a];
  }
  {
    std::vector<int32_t> next(bonded_start.begin(), bonded_start.end() - 1);
    for (size_t q = 0; q < far_row.size(); ++q) bonded[next[far_row[q]]++] = far_nb[q];
  }
  const int64_t most = int64_t(offsets.size()) * 3 * cap + int64_t(g_offsets.size()) * cap +
                       most_bonded;
  std::vector<int32_t> owned(most + kChunk + 1), reverse(most + kChunk + 1);
  for (int32_t i = 0; i < r32; ++i) {
    // the first cap disks of each neighbouring cell, as spans of the cell order, merged
    // where they follow each other; in ascending cell order, so ascending first disk: rows
    // of cells in y order, and each row's (at most 3) cells sorted by x
    std::pair<int32_t, int32_t> spans[9];
    int n_spans = 0;
    int32_t xs[3];
    const int n_x = int(offsets.size());
    for (int q = 0; q < n_x; ++q) {  // (cx + offset) mod n_cx, both in [0, n_cx)
      const int32_t x = cx[i] + offsets[q];
      xs[q] = x >= n_cx ? x - n_cx : x;
    }
    for (int a = 1; a < n_x; ++a)
      for (int b = a; b > 0 && xs[b - 1] > xs[b]; --b) std::swap(xs[b - 1], xs[b]);
    for (int32_t dy = -1; dy <= 1; ++dy) {
      const int32_t y = cy[i] + dy;
      if (y < 0 || y >= n_cy) continue;
      for (int q = 0; q < n_x; ++q) {
        const int64_t c = int64_t(y) * n_cx + xs[q];
        const int32_t first = start[c], size = std::min(start[c + 1] - first, cap);
        if (size > 0) spans[n_spans++] = {first, first + size};
      }
    }
    int64_t n_own = 0, n_rev = 0;
    const T xi = pos[2 * i], yi = pos[2 * i + 1], ri = rad[i];
    const bool mob_i = mobile[i] != 0;
    // the test of the candidates at positions [p0, p1) of the cell order, in chunks of kChunk,
    // branch-free so that it vectorises, then the appends (the wrap is computed for every lane
    // and kept where |dx| >= L / 4, as before)
    auto test = [&](int32_t p0, int32_t p1, T pair_skin) {
      for (int32_t c = p0; c < p1; c += kChunk) {
        int32_t code[kChunk];
        const T* const cx_ = sx.data() + c;
        const T* const cy_ = sy.data() + c;
        const T* const cr_ = sr.data() + c;
        const int32_t* const cj_ = sj.data() + c;
        const int32_t* const cm_ = smob.data() + c;
        const int32_t left = p1 - c;
#pragma omp simd
        for (int32_t l = 0; l < kChunk; ++l) {
          const int32_t j = cj_[l];
          const T ddx0 = cx_[l] - xi;
          const T wrapped = ddx0 - L * std::nearbyint(ddx0 / L);
          const T ddx = std::abs(ddx0) >= quarter_L ? wrapped : ddx0;
          const T ddy = cy_[l] - yi;
          const T reach = (ri + cr_[l]) + pair_skin;
          const bool ok = (l < left) & (j != i) & (mob_i | (cm_[l] != 0)) &
                          (ddx * ddx + ddy * ddy < reach * reach);
          const bool owns = (j >= r32) | (ddx > T(0)) | ((ddx == T(0)) & (ddy > T(0)));
          code[l] = ok ? (owns ? 1 : 2) : 0;
        }
        for (int32_t l = 0; l < kChunk; ++l) {
          owned[n_own] = cj_[l];
          reverse[n_rev] = cj_[l];
          n_own += code[l] == 1;
          n_rev += code[l] == 2;
        }
      }
    };
    for (int q = 0; q < n_spans; ++q) {
      const int32_t p0 = spans[q].first;
      int32_t p1 = spans[q].second;
      while (q + 1 < n_spans && spans[q + 1].first == p1) p1 = spans[++q].second;
      test(p0, p1, skin);
    }
    // the ground's cells (a fixed row never pairs with the ground); a row higher than any
    // ground pair's reach above the top ground disk fails every test, so it skips them
    if (mob_i && G > 0 && !(yi - g_top > T(2) * ((ri + g_rad) + ground_skin))) {
      const int32_t gi = floor_mod(floor_index(xi / gcell_x), n_gx);
      int32_t gs[3];
      const int n_g = int(g_offsets.size());
      for (int q = 0; q < n_g; ++q) {
        const int32_t x = gi + g_offsets[q];
        gs[q] = x >= n_gx ? x - n_gx : x;
      }
      for (int q = 0; q < n_g; ++q) {
        const int32_t first = g_start[gs[q]];
        const int32_t size = std::min(g_start[gs[q] + 1] - first, cap);
        test(int32_t(R) + first, int32_t(R) + first + size, ground_skin);
      }
    }
    for (int32_t q = bonded_start[i]; q < bonded_start[i + 1]; ++q) {  // beyond the cutoff
      const int32_t j = bonded[q];
      T ddx = pos[2 * j] - xi;
      if (std::abs(ddx) >= quarter_L) ddx = ddx - L * std::nearbyint(ddx / L);
      const T ddy = pos[2 * j + 1] - yi;
      const bool owns = (j >= r32) | (ddx > T(0)) | ((ddx == T(0)) & (ddy > T(0)));
      owned[n_own] = j;
      reverse[n_rev] = j;
      n_own += owns;
      n_rev += !owns;
    }
    fill_row(owned.data(), n_own, K, R, i, n32, nbr, &over);
    fill_row(reverse.data(), n_rev, Kr, R, i, n32, rev_row, &over);
  }
  // --- the table's constants and the reverse slots
  for (int64_t s = 0; s < K * R; ++s) {
    const int32_t j = std::min(nbr[s], n32 - 1);
    nb_rad[s] = rad[j];
    nb_mass[s] = mass[j];
    nb_mob[s] = mobile[j] != 0 && nbr[s] < n32;
  }
  for (int64_t kk = 0; kk < Kr; ++kk) {
    for (int32_t i = 0; i < r32; ++i) {
      const int32_t o = rev_row[kk * R + i];
      const int32_t oc = o < 0 ? 0 : (o > r32 - 1 ? r32 - 1 : o);
      int32_t slot = 0;
      bool hit = false;
      for (int64_t k = K - 1; k >= 0; --k) {  // the first slot holding i (a row lists it once)
        const bool here = nbr[k * R + oc] == i;
        slot = here ? int32_t(k) : slot;
        hit |= here;
      }
      rev_slot[kk * R + i] = slot;
      if (o < n32 && !hit) over = true;  // the owner had no room for it
    }
  }
  *overflow = over;
  // --- where each slot's pair sits in the other table: its own row, or its neighbour's row
  auto find = [&](const int32_t* a, int64_t ka, const int32_t* b, int64_t kb, int64_t s,
                  int32_t i) -> int64_t {  // slot s of table a (row i) in table b, or -1
    const int32_t j = a[s];
    if (j >= n32 || j < 0) return -1;
    for (int64_t k = 0; k < kb; ++k)
      if (b[k * R + i] == j) return k * R + i;
    if (j < r32)
      for (int64_t k = 0; k < kb; ++k)
        if (b[k * R + j] == i) return k * R + j;
    return -1;
  };
  for (int64_t k = 0; k < K; ++k)
    for (int32_t i = 0; i < r32; ++i) src[k * R + i] = int32_t(find(nbr, K, old_nbr, Ko, k * R + i, i));
  int32_t err = 0;
  for (int64_t k = 0; k < Ko; ++k)
    for (int32_t i = 0; i < r32; ++i) {
      const int64_t s = k * R + i;
      if (old_nbr[s] < n32 && old_bond[s] > T(0) && find(old_nbr, Ko, nbr, K, s, i) < 0)
        err |= bond_lost_bit;
    }
  return err;
}

ffi::Error RebuildImpl(ffi::AnyBuffer pos, ffi::AnyBuffer rad, ffi::AnyBuffer mass,
                       ffi::Buffer<ffi::S32> mobile, ffi::Buffer<ffi::S32> old_nbr,
                       ffi::AnyBuffer old_bond, ffi::Result<ffi::Buffer<ffi::S32>> nbr,
                       ffi::Result<ffi::AnyBuffer> nb_rad, ffi::Result<ffi::AnyBuffer> nb_mass,
                       ffi::Result<ffi::Buffer<ffi::PRED>> nb_mob,
                       ffi::Result<ffi::Buffer<ffi::S32>> rev_slot,
                       ffi::Result<ffi::Buffer<ffi::S32>> rev_row,
                       ffi::Result<ffi::Buffer<ffi::PRED>> overflow,
                       ffi::Result<ffi::Buffer<ffi::S32>> src,
                       ffi::Result<ffi::Buffer<ffi::S32>> err, int64_t n_cx, int64_t n_cy,
                       int64_t cap, double cell_x, double cell_y, double y_offset,
                       double length, double skin, double ground_skin, int64_t n_gx,
                       double ground_cell_x, int64_t bond_lost_bit) {
  const Grid g{n_cx, n_cy, cap, n_gx, cell_x, cell_y, y_offset, length, skin, ground_skin,
               ground_cell_x};
  const auto dn = nbr->dimensions(), dr = rev_row->dimensions(), dold = old_nbr.dimensions();
  if (dn.size() != 2 || dr.size() != 2 || dold.size() != 2)
    return ffi::Error::InvalidArgument("snowjax_rebuild: tables must be [K, R]");
  const int64_t n = rad.element_count(), R = dn[1];
  if (dr[1] != R || dold[1] != R || R > n || n < 1 || n_cx < 1 || n_cy < 1 || n_gx < 1)
    return ffi::Error::InvalidArgument("snowjax_rebuild: inconsistent sizes");
  if (old_bond.element_count() != old_nbr.element_count())
    return ffi::Error::InvalidArgument("snowjax_rebuild: old bond and table differ in size");
  auto run = [&](auto zero) {
    using T = decltype(zero);
    err->typed_data()[0] = Rebuild<T>(
        g, n, dn[0], dr[0], dold[0], R, pos.typed_data<T>(), rad.typed_data<T>(),
        mass.typed_data<T>(), mobile.typed_data(), old_nbr.typed_data(),
        old_bond.typed_data<T>(), int32_t(bond_lost_bit), nbr->typed_data(),
        nb_rad->typed_data<T>(), nb_mass->typed_data<T>(), nb_mob->typed_data(),
        rev_slot->typed_data(), rev_row->typed_data(), overflow->typed_data(),
        src->typed_data());
    return ffi::Error::Success();
  };
  switch (pos.element_type()) {
    case ffi::F32:
      return run(0.0f);
    case ffi::F64:
      return run(0.0);
    default:
      return ffi::Error::InvalidArgument("snowjax_rebuild: float32 or float64 only");
  }
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    SnowjaxRebuild, RebuildImpl,
    ffi::Ffi::Bind()
        .Arg<ffi::AnyBuffer>()  // position [N, 2]
        .Arg<ffi::AnyBuffer>()  // radius [N]
        .Arg<ffi::AnyBuffer>()  // mass [N]
        .Arg<ffi::Buffer<ffi::S32>>()  // mobile [N]
        .Arg<ffi::Buffer<ffi::S32>>()  // old nbr [Ko, R]
        .Arg<ffi::AnyBuffer>()  // old bond [Ko, R]
        .Ret<ffi::Buffer<ffi::S32>>()  // nbr [K, R]
        .Ret<ffi::AnyBuffer>()  // nb_radius
        .Ret<ffi::AnyBuffer>()  // nb_mass
        .Ret<ffi::Buffer<ffi::PRED>>()  // nb_mobile
        .Ret<ffi::Buffer<ffi::S32>>()  // rev_slot [Kr, R]
        .Ret<ffi::Buffer<ffi::S32>>()  // rev_row [Kr, R]
        .Ret<ffi::Buffer<ffi::PRED>>()  // did_buffer_overflow []
        .Ret<ffi::Buffer<ffi::S32>>()  // each new slot's old flat slot k R + row (-1: none)
        .Ret<ffi::Buffer<ffi::S32>>()  // error bits (BOND_LOST)
        .Attr<int64_t>("n_cx")
        .Attr<int64_t>("n_cy")
        .Attr<int64_t>("cap")
        .Attr<double>("cell_x")
        .Attr<double>("cell_y")
        .Attr<double>("y_offset")
        .Attr<double>("length")
        .Attr<double>("skin")
        .Attr<double>("ground_skin")
        .Attr<int64_t>("n_gx")
        .Attr<double>("ground_cell_x")
        .Attr<int64_t>("bond_lost_bit"));
