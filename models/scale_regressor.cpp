#include "models/scale_regressor.h"

#include "graph/ops.h"
#include "graph/ops/activation.h"
#include "graph/ops/pool.h"

#include <algorithm>
#include <cmath>

namespace clg::models {

Tensor ScaleRegressor::operator()(Tensor f4, bool training, uint64_t dropout_seed) const {
  Graph& g = f4.graph();
  Graph::Scope s(g, "scale_regressor");
  Tensor x = f4;
  if (opts.attention) x = spatial_self_attention(x, attention, {opts.heads, opts.scale_logits});
  for (const auto& b : blocks) {
    Tensor h = relu(b.bn1(b.conv1(x), training));
    h = b.bn2(b.conv2(h), training);
    x = relu(h + x);
  }
  int64_t n = x.dim(0);
  Tensor v = reshape(global_avg_pool(x), {n, x.dim(1)});
  auto drop = [&](Tensor t, uint64_t k) {
    return opts.dropout > 0 ? dropout(t, opts.dropout, training, dropout_seed * 2 + k) : t;
  };
  v = drop(relu(fc1(v)), 0);
  v = drop(relu(fc2(v)), 1);
  Tensor logits = fc3(v);
  Tensor scale;
  if (opts.probabilistic) {
    std::vector<double> bins(static_cast<size_t>(opts.bins));
    for (size_t i = 0; i < bins.size(); ++i)
      bins[i] = opts.bins > 1 ? opts.d_max * static_cast<double>(i) / static_cast<double>(opts.bins - 1) : opts.d_max;
    Tensor bin_values = g.constant(g.scope_prefix() + "bins", {1, opts.bins}, bins);
    scale = sum(softmax(logits, -1) * bin_values, {1}, true);
  } else {
    scale = softplus(logits);
  }
  scale = clamp(scale, opts.min_scale_fraction * opts.d_max, 1e30);
  return reshape(scale, {n, 1, 1, 1});
}

ScaleRegressor make_scale_regressor(Graph& g, const std::string& prefix, int64_t channels, int64_t h_max,
                                    int64_t w_max, const ScaleRegressorOptions& opts, uint64_t seed) {
  ScaleRegressor r;
  r.opts = opts;
  if (opts.attention)
    r.attention = make_attention_params(g, prefix + ".attention", channels, opts.key_dim, h_max, w_max, opts.heads, seed);
  for (int b = 0; b < 2; ++b) {
    std::string p = prefix + ".res." + std::to_string(b);
    auto& blk = r.blocks[static_cast<size_t>(b)];
    blk.conv1 = nn::make_conv2d(g, p + ".conv1", channels, channels, 3, 1, 1, false, PaddingMode::Zeros,
                                nn::ConvInit::TorchDefault, seed);
    blk.bn1 = make_batch_norm2d(g, p + ".bn1", channels);
    blk.conv2 = nn::make_conv2d(g, p + ".conv2", channels, channels, 3, 1, 1, false, PaddingMode::Zeros,
                                nn::ConvInit::TorchDefault, seed);
    blk.bn2 = make_batch_norm2d(g, p + ".bn2", channels);
  }
  r.fc1 = nn::make_linear(g, prefix + ".fc.0", channels, 1024, seed);
  r.fc2 = nn::make_linear(g, prefix + ".fc.3", 1024, 1024, seed);
  r.fc3 = nn::make_linear(g, prefix + ".fc.6", 1024, opts.probabilistic ? opts.bins : 1, seed);
  return r;
}

bool is_relative_position_table(const std::string& name) {
  auto ends_with = [&](const std::string& tail) {
    return name.size() >= tail.size() && name.compare(name.size() - tail.size(), tail.size(), tail) == 0;
  };
  return ends_with(".attention.rel_h") || ends_with(".attention.rel_w");
}

std::vector<double> resample_relative_position_table(const std::vector<double>& table, int64_t rows, int64_t cols,
                                                     int64_t rows_out) {
  if (rows < 1 || cols < 1 || rows_out < 1 || static_cast<int64_t>(table.size()) != rows * cols)
    throw GraphError("resample_relative_position_table: a [" + std::to_string(rows) + ", " + std::to_string(cols) +
                     "] table to " + std::to_string(rows_out) + " rows, given " + std::to_string(table.size()) +
                     " values");
  std::vector<double> out(static_cast<size_t>(rows_out * cols));
  const double step = static_cast<double>(rows) / static_cast<double>(rows_out);
  for (int64_t r = 0; r < rows_out; ++r) {
    double src = std::max(0.0, (static_cast<double>(r) + 0.5) * step - 0.5);
    int64_t r0 = std::min(static_cast<int64_t>(std::floor(src)), rows - 1), r1 = std::min(r0 + 1, rows - 1);
    double w1 = src - static_cast<double>(r0), w0 = 1.0 - w1;
    for (int64_t c = 0; c < cols; ++c)
      out[static_cast<size_t>(r * cols + c)] =
          w0 * table[static_cast<size_t>(r0 * cols + c)] + w1 * table[static_cast<size_t>(r1 * cols + c)];
  }
  return out;
}

}  // namespace clg::models
