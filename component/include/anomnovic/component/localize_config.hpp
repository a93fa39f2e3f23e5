// localize_config.hpp: LocalizeConfig as JSON, so that a trained MAE can carry the localization
// thresholds tuned for it (<model dir>/localize.json, written by `anomnovic-train localize`)
// and users can override them (`anomnovic detect --localize FILE`).
//
// The file is one JSON object whose keys are LocalizeConfig's field names (docs/localization.md);
// any subset may be given, the others keep their defaults. table_filter_border is "valid_mean"
// or "zero"; recon_channel_weight is an array of 3 numbers. Unknown keys, wrong types and out-of-
// range values are errors naming the file, the key, the expected type or range and the value.
// Keys starting with "_" are ignored (comments, provenance such as "_tuned_on"). "variants" is an
// array of objects, each holding the fields in which a variant differs from the file's own
// configuration (the others are inherited, whatever the key order); it is written that way too.
// "pool_model" is false or the tree ensemble {"features": F, "base_margin": b, "trees":
// [{"feature":
// [...], "value": [...], "left": [...]}, ...]} (LocalizeConfig::pool_model); "refine_model" is
// false or an array of four such ensembles (LocalizeConfig::refine_model: left, top, right,
// bottom).
#pragma once

#include <string>

#include "anomnovic/component/localize.hpp"
#include "anomnovic/runtime/status.hpp"

namespace anomnovic::component {

// `source` names the text in errors (a file path). Range checks are Localizer::configure's.
runtime::Expected<LocalizeConfig> parse_localize_config(const std::string& text,
                                                        const std::string& source,
                                                        const LocalizeConfig& base = {});
runtime::Expected<LocalizeConfig> load_localize_config(const std::string& path,
                                                       const LocalizeConfig& base = {});
// The thresholds that belong to a model: <model_dir>/localize.json if that file exists (written by
// `anomnovic-train localize`), else LocalizeConfig{}. A present but bad file is an error.
runtime::Expected<LocalizeConfig> model_localize_config(const std::string& model_dir);

// Every field, in declaration order (pretty-printed, 2-space indent, trailing newline; the pool
// model's trees a line each), then the keys of `extra` (a JSON object's text, e.g. the tuner's
// "_tuned_on" provenance; must parse).
std::string localize_config_to_json(const LocalizeConfig& cfg, const std::string& extra = {});

}  // namespace anomnovic::component
