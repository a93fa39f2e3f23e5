// localize_config.cpp: see localize_config.hpp.
#include "anomnovic/component/localize_config.hpp"

#include <algorithm>
#include <charconv>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <nlohmann/json.hpp>
#include <sstream>

namespace anomnovic::component {

using runtime::Expected;
using runtime::make_error;
using runtime::Status;

namespace {

using Json = nlohmann::ordered_json;

std::string type_name(const Json& v) { return v.type_name(); }

// Float -> the shortest decimal that round-trips it (0.3f -> 0.3, not 0.30000001192092896).
double shortest(float f) {
  char buf[64];
  auto res = std::to_chars(buf, buf + sizeof(buf) - 1, f);
  *res.ptr = '\0';
  return std::strtod(buf, nullptr);
}

// "pool_model": false, or {"features": F, "base_margin": b, "trees": [{"feature": [...],
// "value": [...], "left": [...]}, ...]} (Localizer::configure checks the structure); `name` is
// the key (or "refine_model[e]") for the errors.
Expected<PoolModel> parse_pool_model(const Json& v, const std::string& source,
                                     const std::string& name = "pool_model") {
  const std::string at = source + ": \"" + name + "\"";
  PoolModel m;
  if (v.is_boolean() && !v.get<bool>()) return m;
  if (!v.is_object()) {
    return make_error(Status::kInvalidArgument,
                      at + ": expected false or an object, got " + type_name(v));
  }
  auto bad = [&](const std::string& where, const std::string& expected, const Json& got) {
    std::string g = got.dump();
    if (g.size() > 80) g = g.substr(0, 77) + "...";
    return make_error(Status::kInvalidArgument,
                      at + where + ": expected " + expected + ", got " + g);
  };
  bool have_features = false, have_trees = false;
  for (auto it = v.begin(); it != v.end(); ++it) {
    const std::string& k = it.key();
    const Json& x = it.value();
    if (k == "features") {
      if (!x.is_number_integer()) return bad(".features", "an integer", x);
      m.features = x.get<int>();
      have_features = true;
    } else if (k == "base_margin") {
      if (!x.is_number()) return bad(".base_margin", "a number", x);
      m.base_margin = x.get<float>();
    } else if (k == "trees") {
      if (!x.is_array() || x.empty()) return bad(".trees", "a non-empty array", x);
      have_trees = true;
      for (std::size_t t = 0; t < x.size(); ++t) {
        const Json& tree = x[t];
        const std::string tat = ".trees[" + std::to_string(t) + "]";
        if (!tree.is_object() || tree.size() != 3 || !tree.contains("feature") ||
            !tree.contains("value") || !tree.contains("left")) {
          return bad(tat, "an object with \"feature\", \"value\" and \"left\"", tree);
        }
        const Json& f = tree["feature"];
        const Json& val = tree["value"];
        const Json& l = tree["left"];
        if (!f.is_array() || f.empty()) return bad(tat + ".feature", "a non-empty array", f);
        if (!val.is_array() || val.size() != f.size()) {
          return bad(tat + ".value", "an array of " + std::to_string(f.size()) + " numbers", val);
        }
        if (!l.is_array() || l.size() != f.size()) {
          return bad(tat + ".left", "an array of " + std::to_string(f.size()) + " integers", l);
        }
        m.tree_start.push_back(static_cast<std::int32_t>(m.nodes.size()));
        for (std::size_t i = 0; i < f.size(); ++i) {
          auto where = [&](const char* key) {
            std::string w = tat;
            w += key;
            w += '[';
            w += std::to_string(i);
            w += ']';
            return w;
          };
          if (!f[i].is_number_integer()) return bad(where(".feature"), "an integer", f[i]);
          if (!val[i].is_number()) return bad(where(".value"), "a number", val[i]);
          if (!l[i].is_number_integer()) return bad(where(".left"), "an integer", l[i]);
          PoolTreeNode node;
          node.feature = f[i].get<std::int32_t>();
          node.value = val[i].get<float>();
          node.left = l[i].get<std::int32_t>();
          m.nodes.push_back(node);
        }
      }
    } else {
      return make_error(Status::kUnexpected, at + ": unknown key \"" + k + "\"");
    }
  }
  if (!have_features) return make_error(Status::kInvalidArgument, at + ": missing \"features\"");
  if (!have_trees) return make_error(Status::kInvalidArgument, at + ": missing \"trees\"");
  return m;
}

// A float as its shortest round-trip decimal text.
void append_float(std::string* out, float f) {
  char buf[32];
  auto res = std::to_chars(buf, buf + sizeof(buf), f);
  out->append(buf, res.ptr);
}

// A tree ensemble as JSON text, a tree per line (the nodes of ~1000 trees would otherwise take a
// line each), for a value whose key (or array element) is indented by `indent` spaces in a
// 2-space-indented document.
std::string pool_model_text(const PoolModel& m, int indent = 2) {
  std::string in1(static_cast<std::size_t>(indent) + 3, ' ');  // a line break, then the indent
  in1[0] = '\n';
  const std::string in2 = in1 + "  ";
  std::string s =
      "{" + in1 + "\"features\": " + std::to_string(m.features) + "," + in1 + "\"base_margin\": ";
  append_float(&s, m.base_margin);
  s += "," + in1 + "\"trees\": [";
  for (std::size_t t = 0; t < m.tree_start.size(); ++t) {
    const std::size_t b = static_cast<std::size_t>(m.tree_start[t]);
    const std::size_t e = m.tree_end(t);
    s += t ? "," + in2 : in2;
    s += "{\"feature\": [";
    for (std::size_t i = b; i < e; ++i) {
      if (i > b) s += ',';
      s += std::to_string(m.nodes[i].feature);
    }
    s += "], \"value\": [";
    for (std::size_t i = b; i < e; ++i) {
      if (i > b) s += ",";
      append_float(&s, m.nodes[i].value);
    }
    s += "], \"left\": [";
    for (std::size_t i = b; i < e; ++i) {
      if (i > b) s += ',';
      s += std::to_string(m.nodes[i].left);
    }
    s += "]}";
  }
  s += in1 + "]\n" + std::string(static_cast<std::size_t>(indent), ' ') + "}";
  return s;
}

constexpr const char* kPoolPlaceholder = "@pool_model@";
constexpr const char* kRefinePlaceholder = "@refine_model@";
constexpr const char* kRankPlaceholder = "@rank_model@";

}  // namespace

Expected<LocalizeConfig> parse_localize_config(const std::string& text, const std::string& source,
                                               const LocalizeConfig& base) {
  Json j;
  try {
    j = Json::parse(text);
  } catch (const std::exception& e) {
    return make_error(Status::kParseError, source + ": not valid JSON: " + e.what());
  }
  if (!j.is_object()) {
    return make_error(Status::kParseError,
                      source + ": expected a JSON object, got " + type_name(j));
  }
  LocalizeConfig c = base;
  const Json* variants = nullptr;
  for (auto it = j.begin(); it != j.end(); ++it) {
    const std::string& k = it.key();
    const Json& v = it.value();
    if (!k.empty() && k[0] == '_') continue;
    auto bad = [&](const std::string& expected) {
      return make_error(Status::kInvalidArgument,
                        source + ": \"" + k + "\": expected " + expected + ", got " + v.dump());
    };
    auto num = [&](float& dst) -> bool {
      if (!v.is_number()) return false;
      dst = v.get<float>();
      return true;
    };
    auto integer = [&](int& dst) -> bool {
      if (!v.is_number_integer()) return false;
      dst = v.get<int>();
      return true;
    };
    if (k == "table_filter_radius") {
      if (!integer(c.table_filter_radius)) return bad("an integer");
    } else if (k == "table_filter_border") {
      if (v == "valid_mean") {
        c.table_filter_border = FilterBorder::kValidMean;
      } else if (v == "zero") {
        c.table_filter_border = FilterBorder::kZero;
      } else {
        return bad("\"valid_mean\" or \"zero\"");
      }
    } else if (k == "table_threshold") {
      if (!num(c.table_threshold)) return bad("a number");
    } else if (k == "anomaly_threshold") {
      if (!num(c.anomaly_threshold)) return bad("a number");
    } else if (k == "recon_scale") {
      if (!num(c.recon_scale)) return bad("a number");
    } else if (k == "recon_channel_weight") {
      if (!v.is_array() || v.size() != 3) return bad("an array of 3 numbers");
      for (int i = 0; i < 3; ++i) {
        if (!v[i].is_number()) return bad("an array of 3 numbers");
        c.recon_channel_weight[i] = v[i].get<float>();
      }
    } else if (k == "recon_threshold") {
      if (!num(c.recon_threshold)) return bad("a number");
    } else if (k == "connectivity") {
      if (!integer(c.connectivity)) return bad("4 or 8");
    } else if (k == "min_area") {
      if (!integer(c.min_area)) return bad("an integer");
    } else if (k == "max_components") {
      if (!integer(c.max_components)) return bad("an integer");
    } else if (k == "merge_iou") {
      if (!num(c.merge_iou)) return bad("a number");
    } else if (k == "multi_intersect_frac") {
      if (!num(c.multi_intersect_frac)) return bad("a number");
    } else if (k == "multi_intersect_count") {
      if (!integer(c.multi_intersect_count)) return bad("an integer");
    } else if (k == "score_floor") {
      if (!num(c.score_floor)) return bad("a number");
    } else if (k == "use_mask_iou") {
      if (!v.is_boolean()) return bad("true or false");
      c.use_mask_iou = v.get<bool>();
    } else if (k == "min_score") {
      if (!num(c.min_score)) return bad("a number");
    } else if (k == "score_mix") {
      if (!num(c.score_mix)) return bad("a number");
    } else if (k == "split_depth") {
      if (!integer(c.split_depth)) return bad("an integer");
    } else if (k == "split_rise") {
      if (!integer(c.split_rise)) return bad("an integer");
    } else if (k == "mae_shifts") {
      if (!integer(c.mae_shifts)) return bad("an integer");
    } else if (k == "mae_zoom") {
      if (!num(c.mae_zoom)) return bad("a number");
    } else if (k == "variant_iou") {
      if (!num(c.variant_iou)) return bad("a number");
    } else if (k == "variant_soft") {
      if (!num(c.variant_soft)) return bad("a number");
    } else if (k == "variant_support") {
      if (!num(c.variant_support)) return bad("a number");
    } else if (k == "variant_support_iou") {
      if (!num(c.variant_support_iou)) return bad("a number");
    } else if (k == "pool_model") {
      auto m = parse_pool_model(v, source);
      if (!m) return m.error();
      c.pool_model = std::move(*m);
    } else if (k == "rank_model") {
      auto m = parse_pool_model(v, source, "rank_model");
      if (!m) return m.error();
      c.rank_model = std::move(*m);
    } else if (k == "refine_model") {
      // false, or the ensembles: four (left, top, right, bottom) per stage.
      c.refine_model.clear();
      if (v.is_boolean() && !v.get<bool>()) continue;
      if (!v.is_array() || v.empty() || v.size() % 4 != 0) {
        return bad("false or an array of 4 tree ensembles (left, top, right, bottom) per stage");
      }
      for (std::size_t e = 0; e < v.size(); ++e) {
        // (false for an element gives an empty ensemble, which configure rejects by name)
        auto m = parse_pool_model(v[e], source, "refine_model[" + std::to_string(e) + "]");
        if (!m) return m.error();
        c.refine_model.push_back(std::move(*m));
      }
    } else if (k == "variants") {
      if (!v.is_array()) return bad("an array of configuration objects");
      variants = &v;
    } else if (k == "rescore") {
      // false / null: off; else {"bias": b, "weights": {"<feature>": w, ...}} (absent: 0).
      if (v.is_null() || v == false) {
        c.rescore = false;
        continue;
      }
      const std::string shape = "false or {\"bias\": number, \"weights\": {feature: number}}";
      if (!v.is_object()) return bad(shape);
      c.rescore = true;
      c.rescore_bias = 0.0f;
      std::fill(std::begin(c.rescore_weight), std::end(c.rescore_weight), 0.0f);
      for (auto r = v.begin(); r != v.end(); ++r) {
        if (r.key() == "bias") {
          if (!r.value().is_number()) return bad(shape + " (\"bias\" is not a number)");
          c.rescore_bias = r.value().get<float>();
        } else if (r.key() == "weights") {
          if (!r.value().is_object()) return bad(shape + " (\"weights\" is not an object)");
          for (auto w = r.value().begin(); w != r.value().end(); ++w) {
            const auto* name =
                std::find_if(std::begin(kRescoreFeatureNames), std::end(kRescoreFeatureNames),
                             [&](const char* n) { return w.key() == n; });
            if (name == std::end(kRescoreFeatureNames)) {
              std::string known;
              for (const char* n : kRescoreFeatureNames)
                known += std::string(known.empty() ? "" : ", ") + n;
              return make_error(Status::kInvalidArgument,
                                source + ": \"rescore\": unknown feature \"" + w.key() +
                                    "\" (expected one of " + known + ")");
            }
            if (!w.value().is_number()) {
              return make_error(Status::kInvalidArgument,
                                source + ": \"rescore\": weight \"" + w.key() +
                                    "\": expected a number, got " + w.value().dump());
            }
            c.rescore_weight[name - std::begin(kRescoreFeatureNames)] = w.value().get<float>();
          }
        } else {
          return make_error(Status::kInvalidArgument, source + ": \"rescore\": unknown key \"" +
                                                          r.key() + "\" (expected bias, weights)");
        }
      }
    } else {
      return make_error(Status::kUnexpected,
                        source + ": unknown key \"" + k + "\" (see docs/localization.md)");
    }
  }
  // Variants: each object's fields override this configuration's (whatever order the keys
  // came in), so a variant lists only what differs.
  if (variants != nullptr) {
    c.variants.clear();
    LocalizeConfig parent = c;
    parent.pool_model = {};  // the pool's own, not inherited
    parent.refine_model.clear();
    parent.rank_model = {};
    for (std::size_t i = 0; i < variants->size(); ++i) {
      const Json& v = (*variants)[i];
      const std::string at = source + ": \"variants\"[" + std::to_string(i) + "]";
      if (!v.is_object()) {
        return make_error(Status::kInvalidArgument,
                          at + ": expected a configuration object, got " + v.dump());
      }
      if (v.contains("variants")) {
        return make_error(Status::kInvalidArgument,
                          at + ": a variant has no \"variants\" of its own");
      }
      auto r = parse_localize_config(v.dump(), at, parent);
      if (!r) return r.error();
      c.variants.push_back(std::move(*r));
    }
  }
  // Range checks: the Localizer's own (its messages name the field and the value).
  if (auto probe = Localizer::configure(c, 16, 1); !probe) {
    return make_error(Status::kInvalidArgument, source + ": " + probe.error().message);
  }
  return c;
}

Expected<LocalizeConfig> load_localize_config(const std::string& path, const LocalizeConfig& base) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return make_error(Status::kNotFound, path + ": cannot open");
  std::stringstream ss;
  ss << in.rdbuf();
  return parse_localize_config(ss.str(), path, base);
}

Expected<LocalizeConfig> model_localize_config(const std::string& model_dir) {
  const std::string path = model_dir + "/localize.json";
  std::ifstream probe(path);
  if (!probe) return LocalizeConfig{};
  return load_localize_config(path);
}

namespace {

Json to_json(const LocalizeConfig& c) {
  Json j;
  j["table_filter_radius"] = c.table_filter_radius;
  j["table_filter_border"] =
      c.table_filter_border == FilterBorder::kValidMean ? "valid_mean" : "zero";
  j["table_threshold"] = shortest(c.table_threshold);
  j["anomaly_threshold"] = shortest(c.anomaly_threshold);
  j["recon_scale"] = shortest(c.recon_scale);
  j["recon_channel_weight"] = {shortest(c.recon_channel_weight[0]),
                               shortest(c.recon_channel_weight[1]),
                               shortest(c.recon_channel_weight[2])};
  j["recon_threshold"] = shortest(c.recon_threshold);
  j["connectivity"] = c.connectivity;
  j["min_area"] = c.min_area;
  j["max_components"] = c.max_components;
  j["merge_iou"] = shortest(c.merge_iou);
  j["multi_intersect_frac"] = shortest(c.multi_intersect_frac);
  j["multi_intersect_count"] = c.multi_intersect_count;
  j["score_floor"] = shortest(c.score_floor);
  j["use_mask_iou"] = c.use_mask_iou;
  j["min_score"] = shortest(c.min_score);
  j["score_mix"] = shortest(c.score_mix);
  j["split_depth"] = c.split_depth;
  j["split_rise"] = c.split_rise;
  j["mae_shifts"] = c.mae_shifts;
  j["mae_zoom"] = shortest(c.mae_zoom);
  if (c.rescore) {
    Json w = Json::object();
    for (int k = 0; k < kRescoreFeatures; ++k) {
      w[kRescoreFeatureNames[k]] = shortest(c.rescore_weight[k]);
    }
    j["rescore"] = {{"bias", shortest(c.rescore_bias)}, {"weights", w}};
  } else {
    j["rescore"] = false;
  }
  j["variant_iou"] = shortest(c.variant_iou);
  j["variant_soft"] = shortest(c.variant_soft);
  j["variant_support"] = shortest(c.variant_support);
  j["variant_support_iou"] = shortest(c.variant_support_iou);
  // The tree ensembles: false, or a placeholder that localize_config_to_json replaces with the
  // trees, a tree per line.
  auto trees = [](bool on, const char* placeholder) {
    return on ? Json(placeholder) : Json(false);
  };
  j["pool_model"] = trees(!c.pool_model.empty(), kPoolPlaceholder);
  j["refine_model"] = trees(c.refine(), kRefinePlaceholder);
  j["rank_model"] = trees(!c.rank_model.empty(), kRankPlaceholder);
  // Each variant as the fields in which it differs from this configuration.
  Json vs = Json::array();
  for (const LocalizeConfig& v : c.variants) {
    const Json vj = to_json(v);
    Json diff = Json::object();
    for (auto it = vj.begin(); it != vj.end(); ++it) {
      // The pool's own fields.
      if (it.key().rfind("variant", 0) == 0 || it.key() == "pool_model" ||
          it.key() == "refine_model" || it.key() == "rank_model")
        continue;
      if (j.at(it.key()) != it.value()) diff[it.key()] = it.value();
    }
    vs.push_back(diff);
  }
  j["variants"] = vs;
  return j;
}

}  // namespace

std::string localize_config_to_json(const LocalizeConfig& c, const std::string& extra) {
  Json j = to_json(c);
  if (!extra.empty()) {
    const Json e = Json::parse(extra);
    for (auto it = e.begin(); it != e.end(); ++it) j[it.key()] = it.value();
  }
  std::string text = j.dump(2) + "\n";
  // The tree ensembles in place of their placeholders (each written once, at the top level).
  auto put = [&text](const char* placeholder, const std::string& value) {
    const std::string quoted = std::string("\"") + placeholder + "\"";
    const std::size_t at = text.find(quoted);
    if (at != std::string::npos) text.replace(at, quoted.size(), value);
  };
  if (!c.pool_model.empty()) put(kPoolPlaceholder, pool_model_text(c.pool_model));
  if (!c.rank_model.empty()) put(kRankPlaceholder, pool_model_text(c.rank_model));
  if (c.refine()) {
    std::string r = "[";
    for (std::size_t e = 0; e < c.refine_model.size(); ++e) {
      r += e ? ",\n    " : "\n    ";
      r += pool_model_text(c.refine_model[e], 4);
    }
    put(kRefinePlaceholder, r + "\n  ]");
  }
  return text;
}

}  // namespace anomnovic::component
