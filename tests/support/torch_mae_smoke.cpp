// torch_mae_smoke.cpp: checks of the libtorch MAE reference itself (names/shapes of the
// state dict against models.md §3, sin-cos table, unpatchify layout, deterministic init,
// a tiny forward against a naive double-precision implementation, export round trip).
#include <gtest/gtest.h>
#include <torch/torch.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "anomnovic/runtime/safetensors.hpp"
#include "anomnovic/training/torch_mae.hpp"

namespace anomnovic::testing {
using namespace anomnovic::training;  // TorchMae, MaeConfig, export_mae, ...
namespace {

using Shape = std::vector<std::int64_t>;

// The state dict of models.md §3.1 (6 enc blocks 768/12, 8 dec blocks 512/16, 3 in and 5
// out channels), in facebookresearch state-dict order: the module's own parameters first
// (cls_token, pos_embed, mask_token, decoder_pos_embed), then submodules in __init__ order.
std::vector<std::pair<std::string, Shape>> paper_state_dict() {
  std::vector<std::pair<std::string, Shape>> sd = {
      {"cls_token", {1, 1, 768}},
      {"pos_embed", {1, 197, 768}},
      {"mask_token", {1, 1, 512}},
      {"decoder_pos_embed", {1, 197, 512}},
      {"patch_embed.proj.weight", {768, 3, 16, 16}},
      {"patch_embed.proj.bias", {768}},
  };
  auto block = [&](const std::string& prefix, std::int64_t d) {
    sd.push_back({prefix + ".norm1.weight", {d}});
    sd.push_back({prefix + ".norm1.bias", {d}});
    sd.push_back({prefix + ".attn.qkv.weight", {3 * d, d}});
    sd.push_back({prefix + ".attn.qkv.bias", {3 * d}});
    sd.push_back({prefix + ".attn.proj.weight", {d, d}});
    sd.push_back({prefix + ".attn.proj.bias", {d}});
    sd.push_back({prefix + ".norm2.weight", {d}});
    sd.push_back({prefix + ".norm2.bias", {d}});
    sd.push_back({prefix + ".mlp.fc1.weight", {4 * d, d}});
    sd.push_back({prefix + ".mlp.fc1.bias", {4 * d}});
    sd.push_back({prefix + ".mlp.fc2.weight", {d, 4 * d}});
    sd.push_back({prefix + ".mlp.fc2.bias", {d}});
  };
  for (int i = 0; i < 6; ++i) block("blocks." + std::to_string(i), 768);
  sd.push_back({"norm.weight", {768}});
  sd.push_back({"norm.bias", {768}});
  sd.push_back({"decoder_embed.weight", {512, 768}});
  sd.push_back({"decoder_embed.bias", {512}});
  for (int i = 0; i < 8; ++i) block("decoder_blocks." + std::to_string(i), 512);
  sd.push_back({"decoder_norm.weight", {512}});
  sd.push_back({"decoder_norm.bias", {512}});
  sd.push_back({"decoder_pred.weight", {1280, 512}});
  sd.push_back({"decoder_pred.bias", {1280}});
  return sd;
}

Shape shape_of(const torch::Tensor& t) { return Shape(t.sizes().begin(), t.sizes().end()); }

std::string shape_str(const Shape& s) {
  std::ostringstream o;
  o << "[";
  for (std::size_t i = 0; i < s.size(); ++i) o << (i ? "," : "") << s[i];
  o << "]";
  return o.str();
}

// ---------------------------------------------------------------------------------------
TEST(TorchMae, StateDictNamesShapesAndOrderMatchFacebookresearch) {
  TorchMae mae(MaeConfig{}, /*seed=*/1);
  const auto expected = paper_state_dict();
  const auto params = mae.named_parameters();
  ASSERT_EQ(params.size(), expected.size());
  std::int64_t total = 0;
  for (std::size_t i = 0; i < expected.size(); ++i) {
    const auto& item = params[i];
    EXPECT_EQ(item.key(), expected[i].first) << "entry " << i;
    EXPECT_EQ(shape_of(item.value()), expected[i].second)
        << item.key() << ": expected " << shape_str(expected[i].second) << " got "
        << shape_str(shape_of(item.value()));
    EXPECT_EQ(item.value().scalar_type(), torch::kFloat) << item.key();
    total += item.value().numel();
  }
  // Per enc block 12*768^2 + 13*768 = 7,087,872 (x6); per dec block 12*512^2 + 13*512 =
  // 3,152,384 (x8); plus patch embed 590,592, cls 768, pos 151,296, norm 1,536,
  // decoder_embed 393,728, mask 512, decoder pos 100,864, decoder_norm 1,024, pred 656,640.
  EXPECT_EQ(total, 69'643'264);
  EXPECT_EQ(mae.parameter_count(), total);
  // models.md: "≈ 69.6M".
  EXPECT_NEAR(static_cast<double>(total), 69.6e6, 0.03 * 69.6e6);
  // Fixed tables, as in MAE (requires_grad=False).
  EXPECT_FALSE(params["pos_embed"].requires_grad());
  EXPECT_FALSE(params["decoder_pos_embed"].requires_grad());
  EXPECT_TRUE(params["cls_token"].requires_grad());
}

// ---------------------------------------------------------------------------------------
TEST(TorchMae, SinCosTableMatchesHandComputedEntries) {
  // dim 8, grid 2: quarter = 2 frequencies, w_0 = 1, w_1 = 10000^(-1/2) = 0.01.
  // Row layout: [sin(j w0), sin(j w1), cos(j w0), cos(j w1), sin(i w0), sin(i w1), cos(i w0),
  // cos(i w1)] for token k = i*2 + j, after the zero CLS row.
  const double s1 = 0.8414709848078965, c1 = 0.5403023058681398;      // sin 1, cos 1
  const double s01 = 0.009999833334166664, c01 = 0.9999500004166653;  // sin .01, cos .01
  const double expected[5][8] = {
      {0, 0, 0, 0, 0, 0, 0, 0},              // CLS
      {0, 0, 1, 1, 0, 0, 1, 1},              // i=0 j=0
      {s1, s01, c1, c01, 0, 0, 1, 1},        // i=0 j=1
      {0, 0, 1, 1, s1, s01, c1, c01},        // i=1 j=0
      {s1, s01, c1, c01, s1, s01, c1, c01},  // i=1 j=1
  };
  const torch::Tensor t = sincos_pos_embed(8, 2, true);
  ASSERT_EQ(shape_of(t), (Shape{5, 8}));
  ASSERT_EQ(t.scalar_type(), torch::kFloat);
  auto a = t.accessor<float, 2>();
  for (int r = 0; r < 5; ++r) {
    for (int c = 0; c < 8; ++c) {
      // Stored as float: the double value rounded once (<= 0.5 ulp, < 6e-8 here).
      EXPECT_NEAR(a[r][c], expected[r][c], 6e-8) << "row " << r << " col " << c;
    }
  }
  const torch::Tensor nocls = sincos_pos_embed(8, 2, false);
  ASSERT_EQ(shape_of(nocls), (Shape{4, 8}));
  EXPECT_TRUE(torch::equal(nocls, t.slice(0, 1)));

  // Paper sizes, spot entries from python math (double): D=768, token i=3 j=5 -> row 48,
  // m=10: w = 10000^(-10/192).
  const torch::Tensor e = sincos_pos_embed(768, 14, true);
  ASSERT_EQ(shape_of(e), (Shape{197, 768}));
  auto ea = e.accessor<float, 2>();
  EXPECT_NEAR(ea[48][10], 0.04674651700106571, 1e-8);        // sin(5 w), column half
  EXPECT_NEAR(ea[48][192 + 10], -0.998906784013538, 1e-7);   // cos(5 w)
  EXPECT_NEAR(ea[48][384 + 10], 0.959351480061086, 1e-7);    // sin(3 w), row half
  EXPECT_NEAR(ea[48][576 + 10], -0.2822139927512522, 1e-7);  // cos(3 w)
  // D=512, token i=13 j=0 -> row 183, m=100: w = 10000^(-100/128).
  const torch::Tensor d = sincos_pos_embed(512, 14, true);
  auto da = d.accessor<float, 2>();
  EXPECT_EQ(da[183][100], 0.0f);                                // sin(0)
  EXPECT_EQ(da[183][128 + 100], 1.0f);                          // cos(0)
  EXPECT_NEAR(da[183][256 + 100], 0.009748470310852648, 1e-9);  // sin(13 w)
  EXPECT_NEAR(da[183][384 + 100], 0.9999524825343444, 1e-7);    // cos(13 w)
  EXPECT_TRUE(torch::all(d[0] == 0).item<bool>());

  // The model stores exactly these tables.
  TorchMae mae(MaeConfig{}, /*seed=*/1);
  const auto params = mae.named_parameters();
  EXPECT_TRUE(torch::equal(params["pos_embed"][0], e));
  EXPECT_TRUE(torch::equal(params["decoder_pos_embed"][0], d));
}

// ---------------------------------------------------------------------------------------
TEST(TorchMae, UnpatchifyIsChannelFastestAndPatchifyIsItsInverse) {
  const std::uint64_t seed = 11;
  std::printf("seed %llu\n", static_cast<unsigned long long>(seed));
  torch::manual_seed(seed);
  const int p = 4, g = 3, c = 5, b = 2;
  const torch::Tensor tokens = torch::randn({b, g * g, p * p * c});
  const torch::Tensor img = unpatchify(tokens, p, c);
  ASSERT_EQ(shape_of(img), (Shape{b, c, g * p, g * p}));
  auto ta = tokens.accessor<float, 3>();
  auto ia = img.accessor<float, 4>();
  for (int n = 0; n < b; ++n)
    for (int hi = 0; hi < g; ++hi)
      for (int wj = 0; wj < g; ++wj)
        for (int py = 0; py < p; ++py)
          for (int px = 0; px < p; ++px)
            for (int ch = 0; ch < c; ++ch) {
              ASSERT_EQ(ia[n][ch][hi * p + py][wj * p + px],
                        ta[n][hi * g + wj][(py * p + px) * c + ch])
                  << "n " << n << " hi " << hi << " wj " << wj << " py " << py << " px " << px
                  << " c " << ch;
            }
  // Pure data movement: exact both ways.
  EXPECT_TRUE(torch::equal(patchify(img, p), tokens));
  const torch::Tensor big = torch::randn({1, 5, 224, 224});
  const torch::Tensor big_tokens = patchify(big, 16);
  ASSERT_EQ(shape_of(big_tokens), (Shape{1, 196, 1280}));
  EXPECT_TRUE(torch::equal(unpatchify(big_tokens, 16, 5), big));
}

// ---------------------------------------------------------------------------------------
TEST(TorchMae, InitIsDeterministicPerSeedAndPerturbed) {
  const std::uint64_t seed = 42;
  std::printf("seed %llu (and %llu)\n", static_cast<unsigned long long>(seed),
              static_cast<unsigned long long>(seed + 1));
  torch::manual_seed(999);
  const torch::Tensor before = torch::rand({4});
  torch::manual_seed(999);
  TorchMae a(MaeConfig{}, seed);
  // The global generator is untouched by construction.
  EXPECT_TRUE(torch::equal(torch::rand({4}), before));
  TorchMae b(MaeConfig{}, seed);
  TorchMae c(MaeConfig{}, seed + 1);
  const auto pa = a.named_parameters(), pb = b.named_parameters(), pc = c.named_parameters();
  for (std::size_t i = 0; i < pa.size(); ++i) {
    const std::string& name = pa[i].key();
    EXPECT_TRUE(torch::equal(pa[i].value(), pb[i].value())) << name << " differs for equal seeds";
    const bool fixed = name == "pos_embed" || name == "decoder_pos_embed";
    EXPECT_EQ(torch::equal(pa[i].value(), pc[i].value()), fixed) << name;
  }
  // Perturbations: no zero biases, no unit LayerNorm weights (else those paths go untested).
  for (const auto& item : pa) {
    const std::string& name = item.key();
    const torch::Tensor& t = item.value();
    const double mean = t.mean().item<double>(), sd = t.std().item<double>();
    const bool is_norm = name.find("norm") != std::string::npos;
    const bool is_bias = name.size() > 5 && name.compare(name.size() - 5, 5, ".bias") == 0;
    const bool is_weight = name.size() > 7 && name.compare(name.size() - 7, 7, ".weight") == 0;
    // Sample std of >= 512 normals is within ~10% of sigma; bounds are +-50%.
    if (is_norm && is_weight) {
      EXPECT_NEAR(mean, 1.0, 0.03) << name;
      EXPECT_NEAR(sd, 0.1, 0.05) << name;
    } else if (is_norm && is_bias) {
      EXPECT_NEAR(sd, 0.05, 0.025) << name;
    } else if (is_bias && name != "patch_embed.proj.bias") {
      EXPECT_NEAR(sd, 0.02, 0.01) << name;
    } else if (name == "cls_token" || name == "mask_token") {
      EXPECT_NEAR(sd, 0.02, 0.01) << name;
    } else if (is_weight) {
      // xavier-uniform: std = sqrt(2 / (fan_in + fan_out)).
      const std::int64_t fan_out = t.size(0), fan_in = t.numel() / t.size(0);
      EXPECT_NEAR(sd, std::sqrt(2.0 / static_cast<double>(fan_in + fan_out)),
                  0.05 * std::sqrt(2.0 / static_cast<double>(fan_in + fan_out)))
          << name;
    }
  }
  // Conv bias: default U(+-1/sqrt(768)) plus N(0, 0.02): std = sqrt(1/(3*768) + 0.02^2).
  const double conv_sd = pa["patch_embed.proj.bias"].std().item<double>();
  EXPECT_NEAR(conv_sd, std::sqrt(1.0 / (3.0 * 768.0) + 0.0004), 0.006);
}

// ---------------------------------------------------------------------------------------
// Naive double-precision MAE forward, written from models.md §3 independently of the
// torch graph (loops over the raw parameters by name).
class NaiveMae {
 public:
  NaiveMae(const TorchMae& m) : cfg_(m.config()) {
    for (const auto& item : m.named_parameters()) {
      torch::Tensor t = item.value().detach().to(torch::kDouble).contiguous();
      params_[item.key()] =
          std::vector<double>(t.data_ptr<double>(), t.data_ptr<double>() + t.numel());
    }
  }

  // x: [Cin, S, S] (one image) -> [Cout, S, S].
  std::vector<double> forward(const std::vector<double>& x) const {
    const int p = cfg_.patch_size, g = cfg_.image_size / p, s = cfg_.image_size;
    const int cin = cfg_.in_channels, we = cfg_.enc_width, wd = cfg_.dec_width;
    const int n = 1 + g * g;
    Mat t(n, std::vector<double>(we));
    const auto& pw = P("patch_embed.proj.weight");
    const auto& pb = P("patch_embed.proj.bias");
    const auto& pos = P("pos_embed");
    for (int d = 0; d < we; ++d) t[0][d] = P("cls_token")[d] + pos[d];
    for (int hi = 0; hi < g; ++hi)
      for (int wj = 0; wj < g; ++wj) {
        const int k = 1 + hi * g + wj;
        for (int d = 0; d < we; ++d) {
          double acc = pb[d];
          for (int c = 0; c < cin; ++c)
            for (int py = 0; py < p; ++py)
              for (int px = 0; px < p; ++px)
                acc += pw[((d * cin + c) * p + py) * p + px] *
                       x[(c * s + hi * p + py) * s + wj * p + px];
          t[k][d] = acc + pos[k * we + d];
        }
      }
    for (int i = 0; i < cfg_.enc_depth; ++i)
      t = block(t, "blocks." + std::to_string(i), cfg_.enc_heads);
    t = layer_norm(t, "norm");
    t = linear(t, "decoder_embed");
    const auto& dpos = P("decoder_pos_embed");
    for (int k = 0; k < n; ++k)
      for (int d = 0; d < wd; ++d) t[k][d] += dpos[k * wd + d];
    for (int i = 0; i < cfg_.dec_depth; ++i)
      t = block(t, "decoder_blocks." + std::to_string(i), cfg_.dec_heads);
    t = layer_norm(t, "decoder_norm");
    t = linear(t, "decoder_pred");
    const int cout = cfg_.out_channels;
    std::vector<double> img(static_cast<std::size_t>(cout) * s * s);
    for (int hi = 0; hi < g; ++hi)
      for (int wj = 0; wj < g; ++wj)
        for (int py = 0; py < p; ++py)
          for (int px = 0; px < p; ++px)
            for (int c = 0; c < cout; ++c)
              img[(c * s + hi * p + py) * s + wj * p + px] =
                  t[1 + hi * g + wj][(py * p + px) * cout + c];
    return img;
  }

 private:
  using Mat = std::vector<std::vector<double>>;
  const std::vector<double>& P(const std::string& name) const { return params_.at(name); }

  Mat linear(const Mat& x, const std::string& prefix) const {
    const auto& w = P(prefix + ".weight");
    const auto& b = P(prefix + ".bias");
    const std::size_t in = x[0].size(), out = b.size();
    Mat y(x.size(), std::vector<double>(out));
    for (std::size_t r = 0; r < x.size(); ++r)
      for (std::size_t o = 0; o < out; ++o) {
        double acc = b[o];
        for (std::size_t i = 0; i < in; ++i) acc += w[o * in + i] * x[r][i];
        y[r][o] = acc;
      }
    return y;
  }

  Mat layer_norm(const Mat& x, const std::string& prefix) const {
    const auto& w = P(prefix + ".weight");
    const auto& b = P(prefix + ".bias");
    Mat y = x;
    for (auto& row : y) {
      double mean = 0, var = 0;
      for (double v : row) mean += v;
      mean /= static_cast<double>(row.size());
      for (double v : row) var += (v - mean) * (v - mean);
      var /= static_cast<double>(row.size());  // biased, as nn.LayerNorm
      const double inv = 1.0 / std::sqrt(var + cfg_.layer_norm_eps);
      for (std::size_t d = 0; d < row.size(); ++d) row[d] = (row[d] - mean) * inv * w[d] + b[d];
    }
    return y;
  }

  Mat block(const Mat& x, const std::string& prefix, int heads) const {
    const std::size_t n = x.size(), dim = x[0].size(), hd = dim / heads;
    // attention: qkv rows 0..D-1 = q, D..2D-1 = k, 2D..3D-1 = v; head h = slice h*hd.
    const Mat qkv = linear(layer_norm(x, prefix + ".norm1"), prefix + ".attn.qkv");
    Mat o(n, std::vector<double>(dim, 0.0));
    const double scale = 1.0 / std::sqrt(static_cast<double>(hd));
    for (int h = 0; h < heads; ++h)
      for (std::size_t i = 0; i < n; ++i) {
        std::vector<double> sc(n);
        double mx = -1e300;
        for (std::size_t j = 0; j < n; ++j) {
          double acc = 0;
          for (std::size_t e = 0; e < hd; ++e) acc += qkv[i][h * hd + e] * qkv[j][dim + h * hd + e];
          sc[j] = acc * scale;
          mx = std::max(mx, sc[j]);
        }
        double sum = 0;
        for (double& v : sc) sum += (v = std::exp(v - mx));
        for (std::size_t j = 0; j < n; ++j)
          for (std::size_t e = 0; e < hd; ++e)
            o[i][h * hd + e] += sc[j] / sum * qkv[j][2 * dim + h * hd + e];
      }
    Mat y = x;
    const Mat a = linear(o, prefix + ".attn.proj");
    for (std::size_t i = 0; i < n; ++i)
      for (std::size_t d = 0; d < dim; ++d) y[i][d] += a[i][d];
    Mat hid = linear(layer_norm(y, prefix + ".norm2"), prefix + ".mlp.fc1");
    for (auto& row : hid)
      for (double& v : row) v = 0.5 * v * (1.0 + std::erf(v / std::sqrt(2.0)));  // exact GELU
    const Mat m = linear(hid, prefix + ".mlp.fc2");
    for (std::size_t i = 0; i < n; ++i)
      for (std::size_t d = 0; d < dim; ++d) y[i][d] += m[i][d];
    return y;
  }

  MaeConfig cfg_;
  std::map<std::string, std::vector<double>> params_;
};

TEST(TorchMae, TinyForwardMatchesNaiveDoubleImplementation) {
  MaeConfig cfg;
  cfg.image_size = 12;
  cfg.patch_size = 4;  // 3x3 grid, 10 tokens
  cfg.in_channels = 3;
  cfg.out_channels = 2;
  cfg.enc_width = 16;
  cfg.enc_depth = 2;
  cfg.enc_heads = 2;
  cfg.dec_width = 8;
  cfg.dec_depth = 2;
  cfg.dec_heads = 4;  // head_dim 2
  cfg.mlp_ratio = 2.0;
  const std::uint64_t seed = 5;
  std::printf("seed %llu\n", static_cast<unsigned long long>(seed));
  auto mae = std::make_shared<TorchMae>(cfg, seed);
  mae->eval();
  torch::NoGradGuard no_grad;
  torch::manual_seed(seed);
  const torch::Tensor x = torch::randn({2, 3, 12, 12});
  const torch::Tensor y = mae->forward(x);
  ASSERT_EQ(shape_of(y), (Shape{2, 2, 12, 12}));
  EXPECT_TRUE(torch::equal(y, unpatchify(mae->forward_tokens(x), 4, 2)));

  NaiveMae naive(*mae);
  for (int n = 0; n < 2; ++n) {
    torch::Tensor xn = x[n].to(torch::kDouble).contiguous();
    const std::vector<double> ref = naive.forward(
        std::vector<double>(xn.data_ptr<double>(), xn.data_ptr<double>() + xn.numel()));
    const torch::Tensor got = y[n].contiguous();
    const float* g = got.data_ptr<float>();
    double max_err = 0, max_ref = 0;
    for (std::size_t i = 0; i < ref.size(); ++i) {
      max_err = std::max(max_err, std::abs(g[i] - ref[i]));
      max_ref = std::max(max_ref, std::abs(ref[i]));
    }
    std::printf("image %d: max |torch - naive| = %.3g (max |ref| %.3g)\n", n, max_err, max_ref);
    // float32 graph vs double: dot products of <= 48 terms over 4 blocks of O(1) values give
    // errors ~1e-6; 1e-4 still catches any layout/order mistake (those are O(0.1)).
    EXPECT_LT(max_err, 1e-4);
    EXPECT_GT(max_ref, 0.1);  // the comparison is not vacuous
  }
}

// ---------------------------------------------------------------------------------------
TEST(TorchMae, PaperForwardShapeAndRealisticActivations) {
  const std::uint64_t seed = 3;
  std::printf("seed %llu\n", static_cast<unsigned long long>(seed));
  auto mae = std::make_shared<TorchMae>(MaeConfig{}, seed);
  mae->eval();
  torch::NoGradGuard no_grad;
  torch::manual_seed(seed);
  const torch::Tensor x = torch::randn({2, 3, 224, 224});
  const torch::Tensor tok = mae->forward_tokens(x.slice(0, 0, 1));
  ASSERT_EQ(shape_of(tok), (Shape{1, 196, 1280}));
  const torch::Tensor y1 = mae->forward(x.slice(0, 0, 1));
  ASSERT_EQ(shape_of(y1), (Shape{1, 5, 224, 224}));
  EXPECT_TRUE(torch::equal(y1, unpatchify(tok, 16, 5)));
  EXPECT_TRUE(torch::isfinite(y1).all().item<bool>());
  const double sd = y1.std().item<double>();
  std::printf("output std %.4g mean %.4g\n", sd, y1.mean().item<double>());
  // Random init that neither explodes nor collapses: O(1) outputs.
  EXPECT_GT(sd, 0.05);
  EXPECT_LT(sd, 20.0);
  // Batch rows are independent: batch-2 row 0 equals the batch-1 result up to GEMM
  // blocking differences (float32, K <= 3072).
  const torch::Tensor y2 = mae->forward(x);
  ASSERT_EQ(shape_of(y2), (Shape{2, 5, 224, 224}));
  EXPECT_LT((y2.slice(0, 0, 1) - y1).abs().max().item<double>(), 1e-4);
  EXPECT_GT((y2[1] - y2[0]).abs().max().item<double>(), 0.1);
}

// ---------------------------------------------------------------------------------------
TEST(TorchMae, ExportRoundTripsThroughSafeTensors) {
  namespace fs = std::filesystem;
  const fs::path dir = fs::temp_directory_path() /
                       ("anomnovic_torch_mae_smoke_" + std::to_string(::getpid())) / "mae";
  fs::remove_all(dir.parent_path());
  TorchMae mae(MaeConfig{}, /*seed=*/17);
  ASSERT_TRUE(export_mae(mae, mae.config(), dir.string()).ok());

  auto st = anomnovic::runtime::SafeTensors::open((dir / "model.safetensors").string());
  ASSERT_TRUE(st.has_value()) << st.error().message;
  const auto params = mae.named_parameters();
  ASSERT_EQ(st->tensors().size(), params.size());
  std::vector<anomnovic::runtime::TensorSpec> specs;
  for (std::size_t i = 0; i < params.size(); ++i) {
    const auto& info = st->tensors()[i];
    const torch::Tensor t = params[i].value().contiguous();
    EXPECT_EQ(info.name, params[i].key()) << "file order, entry " << i;
    EXPECT_EQ(info.dtype, anomnovic::runtime::DType::kF32) << info.name;
    EXPECT_EQ(info.shape, shape_of(t)) << info.name;
    const auto bytes = st->bytes(info);
    ASSERT_EQ(bytes.size(), static_cast<std::size_t>(t.numel()) * sizeof(float)) << info.name;
    EXPECT_EQ(std::memcmp(bytes.data(), t.data_ptr<float>(), bytes.size()), 0) << info.name;
    specs.push_back({params[i].key(), shape_of(t)});
  }
  EXPECT_TRUE(anomnovic::runtime::check_tensors(*st, specs).ok());

  std::ifstream f(dir / "config.json");
  ASSERT_TRUE(f.good());
  const std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  const nlohmann::json got = nlohmann::json::parse(text);
  const nlohmann::json want = nlohmann::json::parse(R"({
    "architecture": "mae_vit",
    "image_size": 224, "patch_size": 16, "in_channels": 3, "out_channels": 5,
    "encoder": {"width": 768, "depth": 6, "heads": 12},
    "decoder": {"width": 512, "depth": 8, "heads": 16},
    "mlp_ratio": 4.0,
    "layer_norm_eps": 1e-06,
    "input_mean": [0.485, 0.456, 0.406],
    "input_std": [0.229, 0.224, 0.225]
  })");
  EXPECT_EQ(got, want) << text;
  EXPECT_TRUE(got["mlp_ratio"].is_number_float());  // 4.0, not 4
  fs::remove_all(dir.parent_path());
}

}  // namespace
}  // namespace anomnovic::testing
