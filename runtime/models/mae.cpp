// mae.cpp: the MAE graph. Node order per forward (batch B, T = grid^2 + 1 tokens):
//   patchify -> patch-embed GEMM (+bias, +pos_embed[1:]) into x rows 1..T-1 -> cls row
//   encoder blocks: LN1 -> qkv GEMM -> attention -> proj GEMM (+x) -> LN2 -> fc1 GEMM (GELU)
//                   -> fc2 GEMM (+x)
//   norm -> decoder_embed GEMM (+decoder_pos_embed) -> decoder blocks (same) -> decoder_norm
//   -> decoder_pred GEMM on rows 1..T-1 -> unpatchify
#include "anomnovic/runtime/mae.hpp"

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>

#include "../src/json_config.hpp"
#include "vit_builder.hpp"

namespace anomnovic::runtime {
namespace {

using kernels::Activation;
using kernels::KernelTable;

std::size_t round_up16(std::size_t n) { return (n + 15) / 16 * 16; }

struct BlockOffsets {
  std::size_t norm1_w, norm1_b, qkv_w, qkv_b, proj_w, proj_b, norm2_w, norm2_b, fc1_w, fc1_b, fc2_w,
      fc2_b;
};

BlockOffsets plan_block(vit::ParamLayout& L, const std::string& prefix, int d, int mlp) {
  BlockOffsets b{};
  b.norm1_w = L.copy(prefix + "norm1.weight", {d});
  b.norm1_b = L.copy(prefix + "norm1.bias", {d});
  b.qkv_w = L.linear(prefix + "attn.qkv.weight", {3 * d, d}, 3 * d, d);
  b.qkv_b = L.copy(prefix + "attn.qkv.bias", {3 * d});
  b.proj_w = L.linear(prefix + "attn.proj.weight", {d, d}, d, d);
  b.proj_b = L.copy(prefix + "attn.proj.bias", {d});
  b.norm2_w = L.copy(prefix + "norm2.weight", {d});
  b.norm2_b = L.copy(prefix + "norm2.bias", {d});
  b.fc1_w = L.linear(prefix + "mlp.fc1.weight", {mlp, d}, mlp, d);
  b.fc1_b = L.copy(prefix + "mlp.fc1.bias", {mlp});
  b.fc2_w = L.linear(prefix + "mlp.fc2.weight", {d, mlp}, d, mlp);
  b.fc2_b = L.copy(prefix + "mlp.fc2.bias", {d});
  return b;
}

void add_block_specs(std::vector<TensorSpec>& s, const std::string& prefix, int d, int mlp) {
  s.push_back({prefix + "norm1.weight", {d}});
  s.push_back({prefix + "norm1.bias", {d}});
  s.push_back({prefix + "attn.qkv.weight", {3 * d, d}});
  s.push_back({prefix + "attn.qkv.bias", {3 * d}});
  s.push_back({prefix + "attn.proj.weight", {d, d}});
  s.push_back({prefix + "attn.proj.bias", {d}});
  s.push_back({prefix + "norm2.weight", {d}});
  s.push_back({prefix + "norm2.bias", {d}});
  s.push_back({prefix + "mlp.fc1.weight", {mlp, d}});
  s.push_back({prefix + "mlp.fc1.bias", {mlp}});
  s.push_back({prefix + "mlp.fc2.weight", {d, mlp}});
  s.push_back({prefix + "mlp.fc2.bias", {d}});
}

// One timm-0.3.2 block: x += proj(attn(norm1(x))); x += fc2(gelu(fc1(norm2(x)))).
void add_block(vit::GraphBuilder& b, const std::string& name, const BlockOffsets& o, float* params,
               const vit::Work& wk, int d, int heads, int mlp, int q_block) {
  auto P = [&](std::size_t off) { return params + off / sizeof(float); };
  b.layer_norm(name + ".norm1", wk.x, wk.h, d, P(o.norm1_w), P(o.norm1_b));
  b.gemm(name + ".attn.qkv", wk.h, d, P(o.qkv_w), P(o.qkv_b), wk.qkv, 3 * d, 3 * d, d,
         Activation::kNone, nullptr);
  b.attention(name + ".attn", wk, d, heads, q_block);
  b.gemm(name + ".attn.proj", wk.attn, d, P(o.proj_w), P(o.proj_b), wk.x, d, d, d,
         Activation::kNone, wk.x);
  b.layer_norm(name + ".norm2", wk.x, wk.h, d, P(o.norm2_w), P(o.norm2_b));
  b.gemm(name + ".mlp.fc1", wk.h, d, P(o.fc1_w), P(o.fc1_b), wk.mlp, mlp, mlp, d, Activation::kGelu,
         nullptr);
  b.gemm(name + ".mlp.fc2", wk.mlp, mlp, P(o.fc2_w), P(o.fc2_b), wk.x, d, d, mlp, Activation::kNone,
         wk.x);
}

}  // namespace

double MaeConfig::flops() const noexcept {
  const double T = tokens();
  auto layer = [T](double d, double f) { return 4 * T * d * d + 2 * T * T * d + 2 * T * d * f; };
  const double patch =
      static_cast<double>(grid() * grid()) * in_channels * patch_size * patch_size * enc_width;
  const double pred =
      static_cast<double>(grid() * grid()) * dec_width * (patch_size * patch_size * out_channels);
  const double macs = enc_depth * layer(enc_width, enc_mlp()) +
                      dec_depth * layer(dec_width, dec_mlp()) + patch + T * enc_width * dec_width +
                      pred;
  return 2 * macs;
}

Expected<MaeConfig> parse_mae_config(const std::string& path) {
  auto root = json_config::read_object(path);
  if (!root) return root.error();
  json_config::Reader r(*root, path);
  MaeConfig c;
  r.reject_unknown(
      "", {"architecture", "image_size", "patch_size", "in_channels", "out_channels", "encoder",
           "decoder", "mlp_ratio", "layer_norm_eps", "input_mean", "input_std"});
  r.reject_unknown("encoder", {"width", "depth", "heads"});
  r.reject_unknown("decoder", {"width", "depth", "heads"});
  const std::string arch = r.get_string("architecture");
  if (r.ok() && arch != "mae_vit")
    r.fail("architecture", "expected \"mae_vit\", got \"" + arch + "\"");
  c.image_size = r.get_int("image_size", 16, 4096);
  c.patch_size = r.get_int("patch_size", 1, 256);
  c.in_channels = r.get_int("in_channels", 1, 3);
  c.out_channels = r.get_int("out_channels", 1, 64);
  c.enc_width = r.get_int("encoder.width", 8, 8192);
  c.enc_depth = r.get_int("encoder.depth", 1, 128);
  c.enc_heads = r.get_int("encoder.heads", 1, 128);
  c.dec_width = r.get_int("decoder.width", 8, 8192);
  c.dec_depth = r.get_int("decoder.depth", 1, 128);
  c.dec_heads = r.get_int("decoder.heads", 1, 128);
  c.mlp_ratio = r.get_number("mlp_ratio", 0.25, 16.0);
  c.layer_norm_eps = r.get_number("layer_norm_eps", 1e-12, 1e-1);
  const std::vector<double> mean = r.get_numbers("input_mean", 3);
  const std::vector<double> stdv = r.get_numbers("input_std", 3);
  for (int i = 0; i < 3; ++i) {
    c.input_mean[i] = static_cast<float>(mean[i]);
    c.input_std[i] = static_cast<float>(stdv[i]);
    if (r.ok() && !(stdv[i] > 0)) r.fail("input_std", "entries must be > 0");
  }
  if (r.ok() && c.image_size % c.patch_size != 0) {
    r.fail("patch_size", "image_size " + std::to_string(c.image_size) +
                             " is not a multiple of patch_size " + std::to_string(c.patch_size));
  }
  if (r.ok() && c.enc_width % c.enc_heads != 0) {
    r.fail("encoder.heads", "width " + std::to_string(c.enc_width) +
                                " is not a multiple of heads " + std::to_string(c.enc_heads));
  }
  if (r.ok() && c.dec_width % c.dec_heads != 0) {
    r.fail("decoder.heads", "width " + std::to_string(c.dec_width) +
                                " is not a multiple of heads " + std::to_string(c.dec_heads));
  }
  const double enc_mlp = c.enc_width * c.mlp_ratio;
  const double dec_mlp = c.dec_width * c.mlp_ratio;
  if (r.ok() && (enc_mlp != std::floor(enc_mlp) || dec_mlp != std::floor(dec_mlp))) {
    r.fail("mlp_ratio", "width * mlp_ratio must be an integer for both encoder and decoder");
  }
  if (!r.ok()) return r.error();
  return c;
}

Result write_mae_config(const MaeConfig& c, const std::string& path) {
  nlohmann::ordered_json j;
  j["architecture"] = "mae_vit";
  j["image_size"] = c.image_size;
  j["patch_size"] = c.patch_size;
  j["in_channels"] = c.in_channels;
  j["out_channels"] = c.out_channels;
  j["encoder"] = {{"width", c.enc_width}, {"depth", c.enc_depth}, {"heads", c.enc_heads}};
  j["decoder"] = {{"width", c.dec_width}, {"depth", c.dec_depth}, {"heads", c.dec_heads}};
  j["mlp_ratio"] = c.mlp_ratio;
  j["layer_norm_eps"] = c.layer_norm_eps;
  j["input_mean"] = {c.input_mean[0], c.input_mean[1], c.input_mean[2]};
  j["input_std"] = {c.input_std[0], c.input_std[1], c.input_std[2]};
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    if (!out) return make_error(Status::kIoError, path + ": cannot open for writing");
    out << j.dump(2) << "\n";
    if (!out) return make_error(Status::kIoError, path + ": write failed");
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    std::remove(tmp.c_str());
    return make_error(Status::kIoError, path + ": cannot rename the temporary file into place");
  }
  return {};
}

std::vector<TensorSpec> mae_tensor_specs(const MaeConfig& c) {
  const int d = c.enc_width, dd = c.dec_width, T = c.tokens(), p = c.patch_size;
  std::vector<TensorSpec> s;
  s.push_back({"cls_token", {1, 1, d}});
  s.push_back({"pos_embed", {1, T, d}});
  s.push_back({"patch_embed.proj.weight", {d, c.in_channels, p, p}});
  s.push_back({"patch_embed.proj.bias", {d}});
  for (int i = 0; i < c.enc_depth; ++i) {
    add_block_specs(s, "blocks." + std::to_string(i) + ".", d, c.enc_mlp());
  }
  s.push_back({"norm.weight", {d}});
  s.push_back({"norm.bias", {d}});
  s.push_back({"decoder_embed.weight", {dd, d}});
  s.push_back({"decoder_embed.bias", {dd}});
  s.push_back({"mask_token", {1, 1, dd}});
  s.push_back({"decoder_pos_embed", {1, T, dd}});
  for (int i = 0; i < c.dec_depth; ++i) {
    add_block_specs(s, "decoder_blocks." + std::to_string(i) + ".", dd, c.dec_mlp());
  }
  s.push_back({"decoder_norm.weight", {dd}});
  s.push_back({"decoder_norm.bias", {dd}});
  s.push_back({"decoder_pred.weight", {p * p * c.out_channels, dd}});
  s.push_back({"decoder_pred.bias", {p * p * c.out_channels}});
  return s;
}

std::size_t MaeModel::input_floats_per_item() const noexcept {
  return static_cast<std::size_t>(config_.in_channels) * config_.image_size * config_.image_size;
}

std::size_t MaeModel::output_floats_per_item() const noexcept {
  return static_cast<std::size_t>(config_.out_channels) * config_.image_size * config_.image_size;
}

Expected<std::unique_ptr<MaeModel>> MaeModel::load(const std::string& dir, WorkerPool& pool,
                                                   const MaeOptions& options) {
  auto config = parse_mae_config(dir + "/config.json");
  if (!config) return config.error();
  auto weights = SafeTensors::open(dir + "/model.safetensors");
  if (!weights) return weights.error();
  return build(*config, *weights, pool, options);
}

Expected<std::unique_ptr<MaeModel>> MaeModel::build(const MaeConfig& c, const SafeTensors& st,
                                                    WorkerPool& pool, const MaeOptions& options) {
  if (!kernels::isa_supported(options.isa)) {
    return make_error(Status::kUnsupported, std::string("MAE: ISA ") +
                                                kernels::to_string(options.isa) +
                                                " is not supported by this CPU");
  }
  if (options.max_batch < 1 || options.max_batch > 64) {
    return make_error(Status::kInvalidArgument, "MAE: max_batch must be in [1, 64], got " +
                                                    std::to_string(options.max_batch));
  }
  const std::vector<TensorSpec> specs = mae_tensor_specs(c);
  if (auto r = check_tensors(st, specs); !r) return r.error();

  const KernelTable& t = kernels::kernel_table(options.isa);
  const int d = c.enc_width, dd = c.dec_width, T = c.tokens(), p = c.patch_size;
  const int G = c.grid(), P = G * G, B = options.max_batch;
  const int pred_n = p * p * c.out_channels;
  const int patch_k = c.in_channels * p * p;

  // ---- parameters: one buffer, packed GEMM weights in the kernel's layout ----------------
  vit::ParamLayout L(t);
  const std::size_t o_cls = L.copy("cls_token", {1, 1, d});
  const std::size_t o_pos = L.copy("pos_embed", {1, T, d});
  const std::size_t o_pe_w =
      L.linear("patch_embed.proj.weight", {d, c.in_channels, p, p}, d, patch_k);
  const std::size_t o_pe_b = L.copy("patch_embed.proj.bias", {d});
  std::vector<BlockOffsets> enc, dec;
  for (int i = 0; i < c.enc_depth; ++i) {
    enc.push_back(plan_block(L, "blocks." + std::to_string(i) + ".", d, c.enc_mlp()));
  }
  const std::size_t o_norm_w = L.copy("norm.weight", {d});
  const std::size_t o_norm_b = L.copy("norm.bias", {d});
  const std::size_t o_de_w = L.linear("decoder_embed.weight", {dd, d}, dd, d);
  const std::size_t o_de_b = L.copy("decoder_embed.bias", {dd});
  const std::size_t o_dpos = L.copy("decoder_pos_embed", {1, T, dd});
  for (int i = 0; i < c.dec_depth; ++i) {
    dec.push_back(plan_block(L, "decoder_blocks." + std::to_string(i) + ".", dd, c.dec_mlp()));
  }
  const std::size_t o_dnorm_w = L.copy("decoder_norm.weight", {dd});
  const std::size_t o_dnorm_b = L.copy("decoder_norm.bias", {dd});
  const std::size_t o_pred_w = L.linear("decoder_pred.weight", {pred_n, dd}, pred_n, dd);
  const std::size_t o_pred_b = L.copy("decoder_pred.bias", {pred_n});
  const std::size_t o_cls_row = L.extra(static_cast<std::size_t>(d));

  std::unique_ptr<MaeModel> m(new MaeModel());
  m->config_ = c;
  m->max_batch_ = options.max_batch;
  if (auto r = m->params_.allocate(L.total_bytes()); !r) return r.error();
  float* params = m->params_.as<float>();
  if (auto r = vit::load_params(L, st, t, params); !r) return r.error();
  auto P_ = [&](std::size_t off) { return params + off / sizeof(float); };
  for (int i = 0; i < d; ++i) P_(o_cls_row)[i] = P_(o_cls)[i] + P_(o_pos)[i];

  // ---- activations: one arena --------------------------------------------------------
  const int wmax = std::max(d, dd);
  const int mlp_max = std::max(c.enc_mlp(), c.dec_mlp());
  // One attention tile per (item, head) up to 256 queries: K and V are packed once per head.
  const int q_blocks = (T + 255) / 256;
  const int q_block = (T + q_blocks - 1) / q_blocks;
  std::size_t scratch_floats = 0;
  for (int k : {d, dd, c.enc_mlp(), c.dec_mlp(), patch_k}) {
    scratch_floats = std::max(scratch_floats, t.gemm_scratch_floats(kGemmMaxTileM, k));
  }
  scratch_floats =
      std::max(scratch_floats, t.attention_scratch_floats(q_block, T, d / c.enc_heads));
  scratch_floats =
      std::max(scratch_floats, t.attention_scratch_floats(q_block, T, dd / c.dec_heads));
  const std::size_t scratch_stride = round_up16(scratch_floats);
  const std::size_t BT = static_cast<std::size_t>(B) * T;

  ArenaPlan plan;
  const std::size_t a_in = plan.add<float>(B * m->input_floats_per_item());
  const std::size_t a_patch = plan.add<float>(static_cast<std::size_t>(B) * P * patch_k);
  const std::size_t a_x = plan.add<float>(BT * d);
  const std::size_t a_y = plan.add<float>(BT * dd);
  const std::size_t a_h = plan.add<float>(BT * wmax);
  const std::size_t a_qkv = plan.add<float>(BT * 3 * wmax);
  const std::size_t a_attn = plan.add<float>(BT * wmax);
  const std::size_t a_mlp = plan.add<float>(BT * mlp_max);
  const std::size_t a_pred = plan.add<float>(static_cast<std::size_t>(B) * P * pred_n);
  const std::size_t a_out = plan.add<float>(B * m->output_floats_per_item());
  const std::size_t a_scratch = plan.add<float>(scratch_stride * pool.size());
  std::size_t packed_a_floats = 0;
  for (int k : {d, dd, c.enc_mlp(), c.dec_mlp()}) {
    packed_a_floats = std::max(packed_a_floats, t.gemm_packed_a_floats(B * T, k));
  }
  const std::size_t a_packed_a = plan.add<float>(packed_a_floats);
  if (auto r = m->arena_.reserve(plan, options.arena_limit_bytes); !r) return r.error();
  Arena& A = m->arena_;
  m->input_ = A.at<float>(a_in);
  m->output_ = A.at<float>(a_out);

  Graph& g = m->graph_;
  vit::GraphBuilder b{
      t, g, A.at<float>(a_scratch), scratch_stride, static_cast<float>(c.layer_norm_eps),
      T, B, A.at<float>(a_packed_a)};

  // patch embedding
  auto pf = std::make_unique<PatchifyNode>();
  pf->image = m->input_;
  pf->rows = A.at<float>(a_patch);
  pf->channels = c.in_channels;
  pf->height = c.image_size;
  pf->width = c.image_size;
  pf->patch = p;
  pf->tile_rows = std::max(1, P / 7);
  g.add_node("patchify", std::move(pf));

  // patch rows -> x rows 1..T-1 of each item, + pos_embed[1:]
  b.item_gemm("patch_embed", P, d, patch_k, A.at<float>(a_patch), patch_k,
              std::ptrdiff_t{P} * patch_k, P_(o_pe_w), P_(o_pe_b), P_(o_pos) + d,
              A.at<float>(a_x) + d, d, std::ptrdiff_t{T} * d);

  auto cls = std::make_unique<SetRowNode>();
  cls->src = P_(o_cls_row);
  cls->cols = d;
  cls->dst = A.at<float>(a_x);
  cls->item_stride = static_cast<std::ptrdiff_t>(T) * d;
  g.add_node("cls_token", std::move(cls));

  vit::Work enc_work{A.at<float>(a_x), A.at<float>(a_h), A.at<float>(a_qkv), A.at<float>(a_attn),
                     A.at<float>(a_mlp)};
  for (int i = 0; i < c.enc_depth; ++i) {
    add_block(b, "blocks." + std::to_string(i), enc[i], params, enc_work, d, c.enc_heads,
              c.enc_mlp(), q_block);
  }
  b.layer_norm("norm", A.at<float>(a_x), A.at<float>(a_h), d, P_(o_norm_w), P_(o_norm_b));

  b.item_gemm("decoder_embed", T, dd, d, A.at<float>(a_h), d, std::ptrdiff_t{T} * d, P_(o_de_w),
              P_(o_de_b), P_(o_dpos), A.at<float>(a_y), dd, std::ptrdiff_t{T} * dd);

  vit::Work dec_work{A.at<float>(a_y), A.at<float>(a_h), A.at<float>(a_qkv), A.at<float>(a_attn),
                     A.at<float>(a_mlp)};
  for (int i = 0; i < c.dec_depth; ++i) {
    add_block(b, "decoder_blocks." + std::to_string(i), dec[i], params, dec_work, dd, c.dec_heads,
              c.dec_mlp(), q_block);
  }
  b.layer_norm("decoder_norm", A.at<float>(a_y), A.at<float>(a_h), dd, P_(o_dnorm_w),
               P_(o_dnorm_b));

  // rows 1..T-1 (the CLS row is dropped) -> per-patch predictions
  b.item_gemm("decoder_pred", P, pred_n, dd, A.at<float>(a_h) + dd, dd, std::ptrdiff_t{T} * dd,
              P_(o_pred_w), P_(o_pred_b), nullptr, A.at<float>(a_pred), pred_n,
              std::ptrdiff_t{P} * pred_n);

  auto up = std::make_unique<UnpatchifyNode>();
  up->pred = A.at<float>(a_pred);
  up->ld_pred = pred_n;
  up->pred_item_stride = static_cast<std::ptrdiff_t>(P) * pred_n;
  up->image = m->output_;
  up->channels = c.out_channels;
  up->grid_h = G;
  up->grid_w = G;
  up->patch = p;
  g.add_node("unpatchify", std::move(up));

  g.finalize(&pool, options.placement, B);
  return m;
}

}  // namespace anomnovic::runtime
