// XLA:CPU custom calls for the sum-tree (cuer_jax/replay/sumtree.py, "native" method).
//
// XLA:CPU pays a fixed cost per op; a batched descent through a k-ary tree is ~8 small ops per
// level, so for B = 256 draws the op overhead, not the arithmetic, is the time. These two
// kernels do a whole descent and a whole parent recompute in one call each. They implement
// exactly the rules documented in sumtree.py (the pure-JAX path is the reference):
//   descend:    at each level the chosen child is the first with positive weight whose
//               inclusive prefix sum exceeds u; if none (float rounding), the last positive
//               child, and u becomes that child's mass. Prefix sums are sequential, and u
//               moves to the child as u minus the mass before it (the pure-JAX path uses
//               "prefix minus the child", which can differ by a rounding step in float32).
//   update:     write the leaves (set, duplicates keep the max; or add, then clamp), then
//               rewrite every ancestor of a touched leaf as the sum of its children.
// Every buffer may carry leading batch dimensions (jax.vmap over seeds, "broadcast_all"):
// the last axis is the per-seed axis and all leading axes are flattened into seeds.
// Built by cuer_jax/replay/native/__init__.py with the C++ compiler on first use.

#include <algorithm>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

template <typename B>
int64_t LastDim(const B& b) {
  auto dims = b.dimensions();
  return dims.size() == 0 ? 1 : dims[dims.size() - 1];
}

// Level by level over the whole batch (not draw by draw): the B child loads of a level are
// independent, so the CPU overlaps their cache misses instead of waiting for each in turn.
template <typename T>
void DescendSeed(const std::vector<const T*>& levels, const std::vector<int64_t>& sizes,
                 const T* u_in, int32_t* out, int64_t batch, std::vector<T>& u) {
  const int64_t depth = static_cast<int64_t>(levels.size()) - 1;
  const int64_t k = sizes[1] / sizes[0];
  u.assign(u_in, u_in + batch);
  for (int64_t b = 0; b < batch; ++b) out[b] = 0;
  for (int64_t d = 1; d <= depth; ++d) {
    const T* level = levels[d];
    // Prefetch every draw's children first: the B loads overlap instead of queueing.
    for (int64_t b = 0; b < batch; ++b) __builtin_prefetch(level + int64_t{out[b]} * k);
    for (int64_t b = 0; b < batch; ++b) {
      const int64_t node = out[b];
      const T* children = level + node * k;
      const T ub = u[b];
      T prefix = 0, left = 0;
      int64_t first = 0, last_positive = 0;
      // Branch-free. Running sums of non-negative numbers never decrease (also in float), so
      // with u >= 0 "the first positive child whose inclusive prefix exceeds u" is the number
      // of children whose inclusive prefix is <= u; ``left`` is the mass before that child.
      for (int64_t j = 0; j < k; ++j) {
        const T c = children[j];
        const bool before = prefix + c <= ub;
        left = before ? prefix + c : left;
        first += before;
        prefix += c;
        last_positive = c > 0 ? j : last_positive;
      }
      if (first < k) {
        u[b] = ub - left;  // >= 0: left <= u by construction
        out[b] = static_cast<int32_t>(node * k + first);
      } else {
        // Past the right edge (rounding): the last positive child, and u stays past the
        // right edge all the way down.
        u[b] = children[last_positive];
        out[b] = static_cast<int32_t>(node * k + last_positive);
      }
    }
  }
}

template <typename T>
ffi::Error Descend(ffi::AnyBuffer u, ffi::RemainingArgs level_args,
                   ffi::Result<ffi::Buffer<ffi::S32>> out) {
  const int64_t batch = LastDim(u);
  const int64_t seeds = batch == 0 ? 0 : static_cast<int64_t>(u.element_count()) / batch;
  std::vector<ffi::AnyBuffer> bufs;
  std::vector<int64_t> sizes;
  for (size_t i = 0; i < level_args.size(); ++i) {
    auto level = level_args.get<ffi::AnyBuffer>(i);
    if (!level.has_value()) return level.error();
    bufs.push_back(*level);
    sizes.push_back(LastDim(*level));
  }
  if (sizes.size() < 2 || sizes[0] != 1) {
    return ffi::Error::InvalidArgument("sum-tree descend: expected the root level first");
  }
  std::vector<const T*> levels(bufs.size());
  std::vector<T> scratch;
  for (int64_t s = 0; s < seeds; ++s) {
    for (size_t d = 0; d < bufs.size(); ++d) {
      levels[d] = static_cast<const T*>(bufs[d].untyped_data()) + s * sizes[d];
    }
    DescendSeed<T>(levels, sizes, static_cast<const T*>(u.untyped_data()) + s * batch,
                   out->typed_data() + s * batch, batch, scratch);
  }
  return ffi::Error::Success();
}

ffi::Error DescendDispatch(ffi::AnyBuffer u, ffi::RemainingArgs levels,
                           ffi::Result<ffi::Buffer<ffi::S32>> out) {
  switch (u.element_type()) {
    case ffi::DataType::F32: return Descend<float>(u, levels, out);
    case ffi::DataType::S32: return Descend<int32_t>(u, levels, out);
    default: return ffi::Error::InvalidArgument("sum-tree descend: dtype must be f32 or s32");
  }
}

enum UpdateOp : int32_t { kSetMax = 0, kAdd = 1, kAddClamp = 2 };

// Arguments: leaf index [.., B] int32, value [.., B], floor [..] (used by kAddClamp), then
// every level, root first. Results: every level, aliased to its input (so only the touched
// leaves and their ancestors are written). ``op``:
//   kSetMax    leaves index[b] = value[b]; duplicates keep the largest value
//   kAdd       leaves index[b] += value[b]; duplicates accumulate (in b order)
//   kAddClamp  kAdd, then each touched leaf = max(leaf, floor)
// then every ancestor of a touched leaf is rewritten as the sum of its children.
template <typename T>
ffi::Error Update(ffi::Buffer<ffi::S32> index, ffi::AnyBuffer value, ffi::AnyBuffer floor,
                  ffi::RemainingArgs level_args, ffi::RemainingRets level_rets, int32_t op) {
  const int64_t batch = LastDim(index);
  const int64_t seeds = batch == 0 ? 0 : static_cast<int64_t>(index.element_count()) / batch;
  const size_t num_levels = level_args.size();
  if (num_levels < 2 || level_rets.size() != num_levels) {
    return ffi::Error::InvalidArgument("sum-tree update: expected every level in and out");
  }
  std::vector<T*> levels(num_levels);
  std::vector<int64_t> sizes(num_levels);
  for (size_t d = 0; d < num_levels; ++d) {
    auto in = level_args.get<ffi::AnyBuffer>(d);
    auto ret = level_rets.get<ffi::AnyBuffer>(d);
    if (!in.has_value()) return in.error();
    if (!ret.has_value()) return ret.error();
    levels[d] = static_cast<T*>((*ret)->untyped_data());
    sizes[d] = LastDim(*in);
    // The results alias the inputs; should XLA ever hand over separate buffers, copy first.
    const T* src = static_cast<const T*>(in->untyped_data());
    if (src != levels[d]) std::copy(src, src + in->element_count(), levels[d]);
  }
  const int64_t k = sizes[1] / sizes[0];
  const int64_t leaf_level = static_cast<int64_t>(num_levels) - 1;
  const int32_t* idx_all = index.typed_data();
  const T* value_all = static_cast<const T*>(value.untyped_data());
  const T* floor_all = static_cast<const T*>(floor.untyped_data());
  std::vector<int64_t> node(batch);
  for (int64_t s = 0; s < seeds; ++s) {
    const int32_t* idx = idx_all + s * batch;
    const T* val = value_all + s * batch;
    T* leaves = levels[leaf_level] + s * sizes[leaf_level];
    for (int64_t b = 0; b < batch; ++b) {
      // sumtree.py promises in-bounds indices to XLA; here a bad one would corrupt memory.
      if (idx[b] < 0 || idx[b] >= sizes[leaf_level]) {
        return ffi::Error::InvalidArgument(
            "sum-tree update: leaf index " + std::to_string(idx[b]) + " outside [0, " +
            std::to_string(sizes[leaf_level]) + ")");
      }
    }
    if (op == kSetMax) {
      for (int64_t b = 0; b < batch; ++b) leaves[idx[b]] = std::numeric_limits<T>::lowest();
      for (int64_t b = 0; b < batch; ++b) leaves[idx[b]] = std::max(leaves[idx[b]], val[b]);
    } else {
      for (int64_t b = 0; b < batch; ++b) leaves[idx[b]] += val[b];
      if (op == kAddClamp) {
        const T lo = floor_all[s];
        for (int64_t b = 0; b < batch; ++b) leaves[idx[b]] = std::max(leaves[idx[b]], lo);
      }
    }
    for (int64_t b = 0; b < batch; ++b) node[b] = idx[b];
    for (int64_t d = leaf_level - 1; d >= 0; --d) {
      const T* below = levels[d + 1] + s * sizes[d + 1];
      T* level = levels[d] + s * sizes[d];
      for (int64_t b = 0; b < batch; ++b) __builtin_prefetch(below + (node[b] / k) * k);
      for (int64_t b = 0; b < batch; ++b) {
        const int64_t p = node[b] / k;
        node[b] = p;
        const T* c = below + p * k;
        T sum = 0;
        for (int64_t j = 0; j < k; ++j) sum += c[j];
        level[p] = sum;
      }
    }
  }
  return ffi::Error::Success();
}

ffi::Error UpdateDispatch(ffi::Buffer<ffi::S32> index, ffi::AnyBuffer value,
                          ffi::AnyBuffer floor, ffi::RemainingArgs levels,
                          ffi::RemainingRets rets, int32_t op) {
  if (op != kSetMax && op != kAdd && op != kAddClamp) {
    return ffi::Error::InvalidArgument("sum-tree update: unknown op");
  }
  switch (value.element_type()) {
    case ffi::DataType::F32: return Update<float>(index, value, floor, levels, rets, op);
    case ffi::DataType::S32: return Update<int32_t>(index, value, floor, levels, rets, op);
    default: return ffi::Error::InvalidArgument("sum-tree update: dtype must be f32 or s32");
  }
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(CuerSumtreeDescend, DescendDispatch,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .RemainingArgs()
                                  .Ret<ffi::Buffer<ffi::S32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(CuerSumtreeUpdate, UpdateDispatch,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .RemainingArgs()
                                  .RemainingRets()
                                  .Attr<int32_t>("op"));
