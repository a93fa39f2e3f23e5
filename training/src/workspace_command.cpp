// workspace_command.cpp: `anomnovic-train workspace` (docs/workspace.md).
#include <CLI/CLI.hpp>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <regex>
#include <set>
#include <thread>

#include "anomnovic/training/commands.hpp"
#include "anomnovic/training/progress.hpp"
#include "anomnovic/training/workspace.hpp"

namespace anomnovic::training {

namespace fs = std::filesystem;
using nlohmann::json;

namespace {

constexpr int kAssetMaxSide = 2048;

std::string frame_name(int i) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%06d", i);
  return buf;
}

bool write_file_atomic(const fs::path& path, const void* data, std::size_t size) {
  const fs::path tmp = path.string() + ".tmp";
  {
    std::ofstream f(tmp, std::ios::binary);
    if (!f) return false;
    f.write(static_cast<const char*>(data), static_cast<std::streamsize>(size));
    if (!f) return false;
  }
  std::error_code ec;
  fs::rename(tmp, path, ec);
  return !ec;
}

bool write_png(const fs::path& path, const cv::Mat& img) {
  std::vector<std::uint8_t> buf;
  cv::Mat bgr = img;
  if (img.channels() == 3) cv::cvtColor(img, bgr, cv::COLOR_RGB2BGR);
  if (!cv::imencode(".png", bgr, buf, {cv::IMWRITE_PNG_COMPRESSION, 1})) return false;
  return write_file_atomic(path, buf.data(), buf.size());
}

bool write_json(const fs::path& path, const json& j, int indent) {
  const std::string s = j.dump(indent);
  return write_file_atomic(path, s.data(), s.size());
}

json to_json(const Eigen::Vector3d& v) { return json::array({v.x(), v.y(), v.z()}); }

json frame_entry(const FrameSpec& s, const RenderedFrame& f, const std::vector<ImageAsset>& tex,
                 const std::vector<ImageAsset>& bgs, const std::vector<Sprite>* sprites) {
  const std::string name = frame_name(s.index);
  json spots = json::array();
  for (const auto& l : s.spots) {
    spots.push_back({{"x", l.x},
                     {"y", l.y},
                     {"sigma", l.sigma},
                     {"intensity", l.intensity},
                     {"colour", l.colour}});
  }
  json arms = json::array();
  for (const auto& a : s.arms) {
    json joints = json::array();
    for (const auto& p : a.joints) joints.push_back(to_json(p));
    arms.push_back({{"joints", joints}, {"radius", a.radius}, {"albedo", a.albedo}});
  }
  json e = {
      {"index", s.index},
      {"file", "images/" + name + ".png"},
      {"table_mask", "table_masks/" + name + ".png"},
      {"seed", s.seed},
      {"pose",
       {{"pan_deg", s.pose.pan_deg}, {"tilt_deg", s.pose.tilt_deg}, {"grid_cell", s.grid_cell}}},
      {"texture", tex[static_cast<std::size_t>(s.texture)].file},
      {"background", bgs[static_cast<std::size_t>(s.background)].file},
      {"lighting",
       {{"ambient", s.ambient},
        {"ambient_colour", s.ambient_colour},
        {"spots", spots},
        {"gradient", {s.grad_x, s.grad_y}},
        {"light_dir", to_json(s.light_dir)},
        {"shadow_strength", s.shadow_strength},
        {"background_gain", s.background_gain},
        {"brightness", s.brightness},
        {"contrast", s.contrast},
        {"temperature", s.temperature},
        {"vignetting", s.vignetting}}},
      {"noise_sigma", s.noise_sigma},
      {"blur_sigma_px_at_1920", s.blur_sigma_px},
      {"arms", arms},
  };
  if (s.scene >= 0) {
    e["scene"] = s.scene;
    json objs = json::array();
    for (const auto& b : f.boxes) {
      const Sprite& sp = (*sprites)[static_cast<std::size_t>(b.sprite)];
      objs.push_back({{"id", sp.id},
                      {"name", sp.name},
                      {"bbox", {b.x, b.y, b.w, b.h}},
                      {"visible_pixels", b.visible_pixels},
                      {"total_pixels", b.total_pixels}});
    }
    e["objects"] = objs;
    e["objects_placed"] = s.objects.size();
  }
  return e;
}

}  // namespace

int workspace_main(int argc, char** argv) {
  CLI::App app{
      "Render synthetic workspace images (table seen by the pan-tilt fisheye head camera), table "
      "masks, and test scenes with COCO ground truth (docs/workspace.md)",
      "anomnovic-train workspace"};
  std::string split = "train", variant = "plain", resolution = "1920x1440", data = "data", out;
  std::string texture;
  int count = 0, threads = 1;
  double min_spacing = WorkspaceParams{}.min_spacing;
  std::uint64_t seed = 0;
  app.add_option("--split", split, "train (clean workspace) or test (scenes with objects + GT)")
      ->check(CLI::IsMember({"train", "test"}));
  app.add_option("--count", count, "Number of images")->required()->check(CLI::Range(1, 10000000));
  app.add_option("--seed", seed, "Seed (image i depends on seed, i and the parameters only)");
  app.add_option("--variant", variant, "plain, or distractors (6 fixed distractor objects)")
      ->check(CLI::IsMember({"plain", "distractors"}));
  app.add_option("--resolution", resolution, "WxH (default 1920x1440)");
  app.add_option("--data", data, "Data directory of tools/fetch_data.sh (default data)");
  app.add_option("--texture", texture,
                 "Table texture: a file of textures.json (default: its first entry), or 'random' "
                 "(a different table per image)");
  app.add_option("--min-spacing", min_spacing,
                 "Test scenes: object centres at least this times the mean of the two sizes "
                 "apart (default 0: objects may lie on top of each other; 0.75: side by side)")
      ->check(CLI::Range(0.0, 2.0));
  app.add_option("--out", out, "Output directory")->required();
  app.add_option("--threads", threads, "Images rendered in parallel (default 1)")
      ->check(CLI::Range(1, 256));
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e);
    return rc == 0 ? 0 : 2;
  }
  int width = 0, height = 0;
  {
    std::smatch m;
    if (!std::regex_match(resolution, m, std::regex(R"((\d{1,5})x(\d{1,5}))"))) {
      std::fprintf(stderr, "--resolution: expected WxH (e.g. 1920x1440), got '%s'\n",
                   resolution.c_str());
      return 2;
    }
    width = std::stoi(m[1]);
    height = std::stoi(m[2]);
    if (width < 16 || height < 16 || width > 8192 || height > 8192) {
      std::fprintf(stderr, "--resolution: W and H must be in [16, 8192], got %dx%d\n", width,
                   height);
      return 2;
    }
  }

  WorkspaceParams params;
  params.split = split == "test" ? Split::kTest : Split::kTrain;
  params.variant = variant == "distractors" ? Variant::kDistractors : Variant::kPlain;
  params.seed = seed;
  params.width = width;
  params.height = height;
  params.min_spacing = min_spacing;

  auto textures = load_assets(data, "textures", kAssetMaxSide);
  if (!textures) {
    std::fprintf(stderr, "%s\n", textures.error().message.c_str());
    return 1;
  }
  auto backgrounds = load_assets(data, "backgrounds", kAssetMaxSide);
  if (!backgrounds) {
    std::fprintf(stderr, "%s\n", backgrounds.error().message.c_str());
    return 1;
  }
  if (texture == "random") {
    params.texture = -1;
  } else if (!texture.empty()) {
    params.texture = -2;
    for (std::size_t i = 0; i < textures->size(); ++i) {
      if ((*textures)[i].file == texture) params.texture = static_cast<int>(i);
    }
    if (params.texture == -2) {
      std::fprintf(stderr, "--texture: '%s' is not a file of %s/textures/textures.json\n",
                   texture.c_str(), data.c_str());
      return 2;
    }
  }
  std::vector<Sprite> test_sprites, distractors;
  if (params.split == Split::kTest) {
    auto s = load_object_pool(data, "test");
    if (!s) {
      std::fprintf(stderr, "%s\n", s.error().message.c_str());
      return 1;
    }
    test_sprites = std::move(*s);
    if (test_sprites.empty()) {
      std::fprintf(stderr, "%s/objects/objects.json: no objects of split \"test\"\n", data.c_str());
      return 1;
    }
  }
  if (params.variant == Variant::kDistractors) {
    auto s = load_object_pool(data, "distractor");
    if (!s) {
      std::fprintf(stderr, "%s\n", s.error().message.c_str());
      return 1;
    }
    distractors = std::move(*s);
    if (distractors.size() < 6) {
      std::fprintf(stderr,
                   "%s/objects/objects.json: the distractors variant needs 6 objects of split "
                   "\"distractor\", got %zu\n",
                   data.c_str(), distractors.size());
      return 1;
    }
  }

  const fs::path root(out);
  std::error_code ec;
  for (const char* sub : {"images", "table_masks", "meta"}) {
    fs::create_directories(root / sub, ec);
    if (ec) {
      std::fprintf(stderr, "%s: cannot create directory: %s\n", (root / sub).string().c_str(),
                   ec.message().c_str());
      return 1;
    }
  }
  // The parameters an image depends on; a resumed run must match them.
  const std::string texture_name =
      params.texture >= 0 ? (*textures)[static_cast<std::size_t>(params.texture)].file : "random";
  json key = {{"split", split},           {"variant", variant},      {"seed", seed},
              {"resolution", resolution}, {"texture", texture_name}, {"format", 1}};
  if (min_spacing > 0) key["min_spacing"] = min_spacing;  // sets made before the option have none
  const fs::path key_path = root / "meta" / "params.json";
  if (fs::exists(key_path)) {
    std::ifstream f(key_path);
    json old;
    try {
      old = json::parse(f);
    } catch (const std::exception& e) {
      std::fprintf(stderr, "%s: not valid JSON (%s)\n", key_path.string().c_str(), e.what());
      return 1;
    }
    if (old != key) {
      std::fprintf(stderr,
                   "%s: this output directory was rendered with other parameters (%s, now %s); "
                   "use another --out\n",
                   key_path.string().c_str(), old.dump().c_str(), key.dump().c_str());
      return 1;
    }
  } else if (!write_json(key_path, key, 2)) {
    std::fprintf(stderr, "%s: cannot write\n", key_path.string().c_str());
    return 1;
  }

  const WorkspaceRenderer renderer(params, &*textures, &*backgrounds, &test_sprites, &distractors);
  const int nt = static_cast<int>(textures->size()), nb = static_cast<int>(backgrounds->size());
  const int ns = static_cast<int>(test_sprites.size());

  std::atomic<int> next{0}, done{0}, skipped{0};
  std::atomic<bool> failed{false};
  std::atomic<long long> render_us{0};
  std::mutex io_mutex;
  std::string error_message;
  const auto t0 = std::chrono::steady_clock::now();
  auto last_print = t0;
  auto progress = [&](bool final) {
    const auto now = std::chrono::steady_clock::now();
    if (!final && now - last_print < std::chrono::seconds(1)) return;
    last_print = now;
    const double el = std::chrono::duration<double>(now - t0).count();
    const int d = done.load(), sk = skipped.load();
    const double rate = el > 0 ? d / el : 0.0;
    const int left = count - d - sk;
    std::fprintf(stderr, "\rworkspace: %d/%d (%d rendered, %d skipped) %.2f img/s, ETA %s   ",
                 d + sk, count, d, sk, rate, rate > 0 ? fmt_duration(left / rate).c_str() : "?");
    if (final) std::fputc('\n', stderr);
    std::fflush(stderr);
  };
  auto worker = [&] {
    for (;;) {
      const int i = next.fetch_add(1);
      if (i >= count || failed.load()) return;
      const std::string name = frame_name(i);
      const fs::path img_path = root / "images" / (name + ".png");
      const fs::path mask_path = root / "table_masks" / (name + ".png");
      const fs::path meta_path = root / "meta" / (name + ".json");
      if (fs::exists(img_path) && fs::exists(mask_path) && fs::exists(meta_path)) {
        ++skipped;
      } else {
        const FrameSpec spec = sample_frame(params, i, nt, nb, ns);
        const auto r0 = std::chrono::steady_clock::now();
        const RenderedFrame f = renderer.render(spec);
        render_us += std::chrono::duration_cast<std::chrono::microseconds>(
                         std::chrono::steady_clock::now() - r0)
                         .count();
        const json entry = frame_entry(spec, f, *textures, *backgrounds, &test_sprites);
        if (!write_png(img_path, f.rgb) || !write_png(mask_path, f.mask) ||
            !write_json(meta_path, entry, -1)) {
          std::lock_guard<std::mutex> lock(io_mutex);
          error_message = root.string() + ": cannot write the files of image " + name;
          failed = true;
          return;
        }
        ++done;
      }
      std::lock_guard<std::mutex> lock(io_mutex);
      progress(false);
    }
  };
  std::vector<std::thread> pool;
  for (int t = 1; t < threads; ++t) pool.emplace_back(worker);
  worker();
  for (auto& t : pool) t.join();
  progress(true);
  if (failed) {
    std::fprintf(stderr, "%s\n", error_message.c_str());
    return 1;
  }

  // Manifest (and GT) from the per-image records.
  const auto& cam = renderer.camera();
  const auto& rig = renderer.rig();
  const auto& table = renderer.table();
  json images = json::array();
  json coco_images = json::array(), annotations = json::array();
  std::map<std::string, int> categories;
  std::vector<json> entries;
  for (int i = 0; i < count; ++i) {
    const fs::path meta_path = root / "meta" / (frame_name(i) + ".json");
    std::ifstream f(meta_path);
    json e;
    try {
      e = json::parse(f);
    } catch (const std::exception& ex) {
      std::fprintf(stderr, "%s: not valid JSON (%s)\n", meta_path.string().c_str(), ex.what());
      return 1;
    }
    if (e.contains("objects")) {
      for (const auto& o : e["objects"]) categories.emplace(o["name"].get<std::string>(), 0);
    }
    entries.push_back(std::move(e));
  }
  int cat_id = 0;
  for (auto& [name, id] : categories) id = ++cat_id;
  int ann_id = 0;
  for (const auto& e : entries) {
    images.push_back(e);
    if (params.split != Split::kTest) continue;
    const int image_id = e["index"].get<int>() + 1;
    coco_images.push_back(
        {{"id", image_id}, {"file_name", e["file"]}, {"width", width}, {"height", height}});
    for (const auto& o : e["objects"]) {
      annotations.push_back({{"id", ++ann_id},
                             {"image_id", image_id},
                             {"category_id", categories[o["name"].get<std::string>()]},
                             {"bbox", o["bbox"]},
                             {"area", o["visible_pixels"]},
                             {"iscrowd", 0}});
    }
  }
  const json manifest = {
      {"params",
       {{"split", split},
        {"variant", variant},
        {"seed", seed},
        {"count", count},
        {"resolution", resolution},
        {"width", width},
        {"height", height},
        {"data", data},
        {"texture", texture_name},
        {"min_spacing", min_spacing}}},
      {"camera",
       {{"model", "kannala-brandt fisheye (OpenCV cv::fisheye), pixel centres at i + 0.5"},
        {"fx", cam.fx},
        {"fy", cam.fy},
        {"cx", cam.cx},
        {"cy", cam.cy},
        {"k", cam.k},
        {"hfov_deg", kDefaultHfovDeg},
        {"joint", to_json(rig.joint)},
        {"eye_forward_m", rig.eye_forward}}},
      {"table",
       {{"x_min", table.x_min},
        {"x_max", table.x_max},
        {"y_min", table.y_min},
        {"y_max", table.y_max}}},
      {"images", images}};
  if (!write_json(root / "manifest.json", manifest, 1)) {
    std::fprintf(stderr, "%s: cannot write\n", (root / "manifest.json").string().c_str());
    return 1;
  }
  if (params.split == Split::kTest) {
    json cats = json::array();
    for (const auto& [name, id] : categories) cats.push_back({{"id", id}, {"name", name}});
    const json gt = {{"images", coco_images}, {"annotations", annotations}, {"categories", cats}};
    if (!write_json(root / "gt.json", gt, -1)) {
      std::fprintf(stderr, "%s: cannot write\n", (root / "gt.json").string().c_str());
      return 1;
    }
  }
  const int d = done.load();
  std::fprintf(stderr, "workspace: %d images in %s (%d rendered, mean render %.1f ms/image)\n",
               count, root.string().c_str(), d, d > 0 ? render_us.load() / 1000.0 / d : 0.0);
  return 0;
}

}  // namespace anomnovic::training
