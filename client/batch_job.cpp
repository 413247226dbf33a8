// Batch job documents, parsed and checked field by field (client/batch_job.h), the job's output
// options and its fingerprint. Why one file of ~420 lines: every field of every job kind goes
// through the same typed readers at the top (checkFields' nearest-key suggestion, text/number/array
// with their limits), and the kinds share them; it renders nothing.
#include "client/batch_job.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>

#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/base/json.h"
#include "core/data/interhand.h"
#include "core/geometry/camera.h"
#include "core/render/neural_render.h"
#include "proto/edit.h"

namespace hvr::client {

namespace pb = hvr::v1;
using nlohmann::json;

namespace {

// Limits on what a job may ask for (a job is trusted like a script, but a typo should not allocate
// terabytes): poses x cameras x appearances.
constexpr size_t kMaxPoses = 1'000'000, kMaxCameras = 10'000, kMaxAppearances = 10'000,
                 kMaxServers = 1'000;
constexpr size_t kMaxFrames = 100'000'000;

// A JSON value as an error shows it: compact, ASCII only (JSON's own escapes), cut after 60
// characters.
std::string shown(const json& v) {
  std::string s = v.dump(-1, ' ', true, json::error_handler_t::replace);
  if (s.size() > 60) s = s.substr(0, 57) + "...";
  return s;
}

size_t editDistance(const std::string& a, const std::string& b) {
  std::vector<size_t> d(b.size() + 1);
  for (size_t j = 0; j <= b.size(); ++j) d[j] = j;
  for (size_t i = 1; i <= a.size(); ++i) {
    size_t prev = d[0];
    d[0] = i;
    for (size_t j = 1; j <= b.size(); ++j) {
      const size_t cur = d[j];
      d[j] = std::min({d[j] + 1, d[j - 1] + 1, prev + (a[i - 1] == b[j - 1] ? 0 : 1)});
      prev = cur;
    }
  }
  return d[b.size()];
}

// Fields are checked by name: a misspelt one ("sampeling") is an error, not a silent default.
void checkFields(const json& obj, const std::vector<std::string>& known, const std::string& where) {
  if (!obj.is_object()) fail(where, " must be a JSON object, not ", shown(obj));
  for (auto it = obj.begin(); it != obj.end(); ++it) {
    if (std::find(known.begin(), known.end(), it.key()) != known.end()) continue;
    std::string best;
    size_t bestD = 3;
    for (auto& k : known)
      if (size_t d = editDistance(it.key(), k); d < bestD) bestD = d, best = k;
    std::string list;
    for (auto& k : known) list += (list.empty() ? "" : ", ") + k;
    fail(where, ": unknown field ", api::echo(it.key()),
         best.empty() ? "" : " (did you mean '" + best + "'?)", "; the fields are: ", list);
  }
}

// Typed fields: absent -> the default; present with the wrong type or out of range -> an error
// naming it.
std::string text(const json& o, const char* key, const std::string& where, std::string def) {
  if (!o.contains(key)) return def;
  const json& v = o[key];
  if (!v.is_string()) fail(where, ": \"", key, "\" is ", shown(v), ", expected a string");
  return v.get<std::string>();
}
int64_t integer(const json& o, const char* key, const std::string& where, int64_t def, int64_t lo,
                int64_t hi) {
  if (!o.contains(key)) return def;
  const json& v = o[key];
  if (!v.is_number_integer() ||
      (v.is_number_unsigned() &&
       v.get<uint64_t>() > uint64_t(std::numeric_limits<int64_t>::max())) ||
      v.get<int64_t>() < lo || v.get<int64_t>() > hi)
    fail(where, ": \"", key, "\" is ", shown(v), ", expected an integer in [", lo, ", ", hi, "]");
  return v.get<int64_t>();
}
double number(const json& o, const char* key, const std::string& where, double def, double lo,
              double hi) {
  if (!o.contains(key)) return def;
  const json& v = o[key];
  if (!v.is_number() || !std::isfinite(v.get<double>()) || v.get<double>() < lo ||
      v.get<double>() > hi)
    fail(where, ": \"", key, "\" is ", shown(v), ", expected a number in [", lo, ", ", hi, "]");
  return v.get<double>();
}
bool boolean(const json& o, const char* key, const std::string& where, bool def) {
  if (!o.contains(key)) return def;
  const json& v = o[key];
  if (!v.is_boolean()) fail(where, ": \"", key, "\" is ", shown(v), ", expected true or false");
  return v.get<bool>();
}
const json& array(const json& o, const char* key, const std::string& where, size_t maxSize) {
  const json& v = o[key];
  if (!v.is_array()) fail(where, ": \"", key, "\" is ", shown(v), ", expected an array");
  if (v.size() > maxSize)
    fail(where, ": \"", key, "\" has ", v.size(), " entries, at most ", maxSize, " allowed");
  return v;
}
std::string oneOf(const json& o, const char* key, const std::string& where, const std::string& def,
                  const std::vector<std::string>& allowed) {
  const std::string s = text(o, key, where, def);
  if (std::find(allowed.begin(), allowed.end(), s) != allowed.end()) return s;
  std::string list;
  for (auto& a : allowed) list += (list.empty() ? "" : ", ") + a;
  fail(where, ": \"", key, "\" is ", api::echo(s), ", expected one of ", list);
}

std::vector<float> floats(const json& v, const std::string& where, size_t n) {
  if (!v.is_array() || v.size() != n) fail(where, " is ", shown(v), ", expected ", n, " numbers");
  std::vector<float> out;
  for (const json& x : v) {
    if (!x.is_number() || !std::isfinite(x.get<double>()))
      fail(where, " is ", shown(v), ", expected ", n, " finite numbers");
    out.push_back(x.get<float>());
  }
  return out;
}

}  // namespace

std::vector<HandPose> readPoses(const std::string& file) {
  const std::string text = readTextFile(file, "poses file");
  std::vector<HandPose> out;
  const size_t first = text.find_first_not_of(" \t\r\n");
  if (first != std::string::npos && text[first] == '[') {
    json j = json::parse(text, nullptr, false);
    if (j.is_discarded() || !j.is_array()) fail(file, ": not a valid JSON array of poses");
    if (j.size() > kMaxPoses) fail(file, ": ", j.size(), " poses, at most ", kMaxPoses);
    for (size_t i = 0; i < j.size(); ++i)
      out.push_back(HandPose::fromJson(j[i].dump(), file + "[" + std::to_string(i) + "]"));
  } else {
    std::stringstream ls(text);
    std::string line;
    int n = 0;
    while (std::getline(ls, line)) {
      ++n;
      if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
      if (out.size() >= kMaxPoses) fail(file, ": more than ", kMaxPoses, " poses");
      out.push_back(HandPose::fromJson(line, file + ":" + std::to_string(n)));
    }
  }
  return out;
}

void fillEdit(const json& j, pb::Edit* e, const std::string& where) {
  checkFields(j,
              {"light_scale", "albedo_shift", "albedo_target", "albedo_clamp", "shadow_bones",
               "name", "comment"},
              where);
  // Types here; ranges in api::validateEdit, the server's own check (one rule for both paths).
  if (j.contains("light_scale"))
    e->set_light_scale(float(number(j, "light_scale", where, 1, -1e30, 1e30)));
  if (j.contains("albedo_shift"))
    for (float x : floats(j["albedo_shift"], where + ": \"albedo_shift\"", 3))
      e->add_albedo_shift(x);
  if (j.contains("albedo_target"))
    for (float x : floats(j["albedo_target"], where + ": \"albedo_target\"", 3))
      e->add_albedo_target_mean(x);
  if (j.contains("albedo_clamp")) e->set_albedo_clamp(boolean(j, "albedo_clamp", where, false));
  if (j.contains("shadow_bones")) {
    const json& b = array(j, "shadow_bones", where, 16);
    for (const json& x : b) {
      if (!x.is_number_integer() || x.get<int64_t>() < 0 || x.get<int64_t>() > 1'000'000)
        fail(where, ": \"shadow_bones\" has ", shown(x), ", expected bone numbers 0..15");
      e->add_shadow_bones(uint32_t(x.get<int64_t>()));
    }
  }
  if (j.contains("name")) text(j, "name", where, "");
  if (j.contains("comment")) text(j, "comment", where, "");
  if (std::string err = api::validateEdit(*e, where); !err.empty()) fail(err);
}

BatchJob parseBatchJob(const std::string& textIn, const std::string& where,
                       const std::string& baseDir) {
  json job = parseJson(textIn, where);
  const std::filesystem::path base(baseDir);
  auto rel = [&](const std::string& p) {
    return std::filesystem::path(p).is_absolute() || base.empty() ? p : (base / p).string();
  };
  checkFields(job,
              {"avatar", "servers", "poses", "poses_file", "cameras", "interhand", "appearances",
               "sampling", "precision", "samples", "seed", "size", "framing", "output_dir",
               "deadline", "encoding", "layers", "half", "png_preview"},
              where);
  BatchJob b;
  if (!job.contains("avatar"))
    fail(where,
         ": missing field 'avatar' (a server avatar name, or a file path for local rendering)");
  b.avatar = text(job, "avatar", where, "");
  if (b.avatar.empty()) fail(where, ": \"avatar\" is empty");
  if (job.contains("servers"))
    for (const json& s : array(job, "servers", where, kMaxServers)) {
      if (!s.is_string() || s.get<std::string>().empty())
        fail(where, ": \"servers\" has ", shown(s), ", expected HOST:PORT strings");
      b.servers.push_back(s.get<std::string>());
    }
  b.avatarGiven = b.avatar;
  if (b.servers.empty()) b.avatar = rel(b.avatar);
  b.sampling = oneOf(job, "sampling", where, "fast", {"fast", "reference"});
  b.precision = oneOf(job, "precision", where, "auto", {"auto", "f32", "bf16"});
  if (b.sampling != "fast" && b.precision == "bf16")
    fail(where, ": \"precision\": \"bf16\" needs \"sampling\": \"fast\"");
  b.samples = int(integer(job, "samples", where, 0, 0, 1024));
  if (b.samples == 1) fail(where, ": \"samples\" is 1, expected 0 (the default, 64) or 2..1024");
  if (job.contains("seed")) {
    const json& v = job["seed"];
    if (!v.is_number_unsigned() && !(v.is_number_integer() && v.get<int64_t>() >= 0))
      fail(where, ": \"seed\" is ", shown(v), ", expected an integer >= 0");
    b.seed = v.get<uint64_t>();
  }
  b.size = int(integer(job, "size", where, 256, 8, kMaxImageSide));
  b.framing = oneOf(job, "framing", where, "union", {"union", "first", "each"});
  b.outDir = rel(text(job, "output_dir", where, "out/batch"));
  if (b.outDir.empty()) fail(where, ": \"output_dir\" is empty");
  b.deadline = number(job, "deadline", where, 600, 0.1, 86400);
  b.encoding = oneOf(job, "encoding", where, "zip", {"zip", "piz", "none", "dwaa", "png"});
  if (job.contains("layers"))
    for (const json& l : array(job, "layers", where, 6)) {
      static const std::vector<std::string> known = {"rgba",  "albedo", "illum",
                                                     "depth", "normal", "occupancy"};
      if (!l.is_string() ||
          std::find(known.begin(), known.end(), l.get<std::string>()) == known.end())
        fail(where, ": \"layers\" has ", shown(l),
             ", expected rgba, albedo, illum, depth, normal or occupancy");
      b.layers.push_back(l.get<std::string>());
    }
  b.half = boolean(job, "half", where, false);
  b.pngPreview = boolean(job, "png_preview", where, false);
  if (b.encoding == "png" && (b.half || b.pngPreview))
    fail(where,
         ": \"encoding\": \"png\" writes 8-bit RGBA; \"half\" and \"png_preview\" apply to EXR "
         "output");
  if (b.encoding == "png")
    if (const std::string e = api::pngLayersError(b.layers); !e.empty())
      fail(where, ": \"encoding\": \"png\" shows one layer: \"layers\" ", e);

  // Items: poses x cameras, or the frames of an InterHand2.6M capture.
  const float scale = 10.f;  // metres -> the network's decimetres (every avatar's cfg.scale)
  if (job.contains("interhand")) {
    if (job.contains("poses") || job.contains("poses_file") || job.contains("cameras"))
      fail(where,
           ": \"interhand\" brings its own poses and cameras; drop \"poses\", \"poses_file\" and "
           "\"cameras\"");
    const json& ih = job["interhand"];
    const std::string w = where + ": interhand";
    checkFields(ih, {"annotations", "split", "subject", "camera", "every", "hands", "mano"}, w);
    InterHandOptions io;
    if (!ih.contains("annotations"))
      fail(w, ": missing field 'annotations' (the InterHand2.6M annotations folder)");
    io.annotations = rel(text(ih, "annotations", w, ""));
    io.split = oneOf(ih, "split", w, "test", {"train", "val", "test"});
    io.subject = text(ih, "subject", w, "");
    io.camera = text(ih, "camera", w, "");
    io.every = int(integer(ih, "every", w, 1, 1, 1'000'000));
    const std::string hands = oneOf(ih, "hands", w, "both", {"both", "right", "left"});
    io.keepHands(hands);
    io.size = b.size;
    io.scale = scale;
    if (!ih.contains("mano"))
      fail(w,
           ": missing field 'mano' (your MANO_RIGHT imported with hvr import mano) for hands_mean, "
           "Th and the ray box");
    HandModel mano = HandModel::load(rel(text(ih, "mano", w, "")));
    for (auto& f : loadInterHand(io, mano)) {
      BatchItem it;
      it.pose45 = f.input.pose45;
      it.root = f.input.root;
      it.camera = true;
      it.K = f.params.cam.K;
      it.width = f.params.cam.width;
      it.height = f.params.cam.height;
      it.transl = f.params.Th / scale;
      it.translOrigin = TranslOrigin::MiddleMcp;  // the annotation's Th places the network origin
      it.box = std::make_pair(Vec3f(f.params.rayBox->first / scale),
                              Vec3f(f.params.rayBox->second / scale));
      it.source = f.fileName;
      // a left hand renders mirrored from a right avatar (and the other way round)
      it.side = f.side;
      it.pose = b.items.size();
      b.items.push_back(it);
    }
    if (b.items.empty())
      fail(where, ": no InterHand frames matched (hand_type ",
           hands == "both" ? "right or left" : hands, " with MANO parameters)");
  } else {
    std::vector<HandPose> poses;
    std::vector<std::string> sources;
    if (job.contains("poses_file")) {
      const std::string file = text(job, "poses_file", where, "");
      poses = readPoses(rel(file));
      for (size_t i = 0; i < poses.size(); ++i)
        sources.push_back(file + "[" + std::to_string(i) + "]");
    }
    if (job.contains("poses")) {
      const json& ps = array(job, "poses", where, kMaxPoses);
      for (size_t i = 0; i < ps.size(); ++i) {
        poses.push_back(
            HandPose::fromJson(ps[i].dump(), where + ": poses[" + std::to_string(i) + "]"));
        sources.push_back("poses[" + std::to_string(i) + "]");
      }
    }
    if (poses.empty()) fail(where, ": no poses ('poses', 'poses_file' or 'interhand')");
    if (poses.size() > kMaxPoses) fail(where, ": ", poses.size(), " poses, at most ", kMaxPoses);
    std::vector<std::optional<Camera>> cameras;
    if (job.contains("cameras")) {
      const json& cs = array(job, "cameras", where, kMaxCameras);
      for (size_t i = 0; i < cs.size(); ++i)
        cameras.push_back(
            Camera::fromJson(cs[i].dump(), where + ": cameras[" + std::to_string(i) + "]"));
    }
    if (cameras.empty()) cameras.push_back(std::nullopt);
    if (poses.size() * cameras.size() > kMaxFrames)
      fail(where, ": ", poses.size(), " poses x ", cameras.size(), " cameras exceed ", kMaxFrames,
           " frames");
    for (size_t p = 0; p < poses.size(); ++p) {
      poses[p].checkForAvatar(where + ": " + sources[p]);
      for (size_t c = 0; c < cameras.size(); ++c) {
        BatchItem it;
        for (int i = 0; i < 45; ++i) it.pose45[i] = poses[p].hand[size_t(i)];
        it.root = poses[p].global_orient;
        it.transl = poses[p].transl;
        it.translOrigin = poses[p].translOrigin;
        it.side = poses[p].side;
        if (cameras[c]) {
          const Camera& cm = *cameras[c];
          it.camera = true;
          it.K = cm.K();
          it.R = cm.R;
          it.t = cm.t;
          it.width = cm.width;
          it.height = cm.height;
        }
        it.pose = p;
        it.cam = c;
        it.source = sources[p];
        b.items.push_back(std::move(it));
      }
    }
  }
  if (job.contains("appearances")) {
    const json& as = array(job, "appearances", where, kMaxAppearances);
    for (size_t i = 0; i < as.size(); ++i) {
      pb::Edit e;
      fillEdit(as[i], &e, where + ": appearances[" + std::to_string(i) + "]");
      b.appearances.push_back(as[i]);
    }
  }
  if (b.appearances.empty()) b.appearances.push_back(json::object());
  if (b.items.size() * b.appearances.size() > kMaxFrames)
    fail(where, ": ", b.items.size(), " items x ", b.appearances.size(), " appearances exceed ",
         kMaxFrames, " frames");
  return b;
}

pb::Output batchOutput(const BatchJob& job) {
  pb::Output o;
  o.set_encoding(job.encoding == "png"    ? pb::ENCODING_PNG
                 : job.encoding == "zip"  ? pb::ENCODING_EXR_ZIP
                 : job.encoding == "none" ? pb::ENCODING_EXR_NONE
                 : job.encoding == "dwaa" ? pb::ENCODING_EXR_DWAA
                                          : pb::ENCODING_EXR_PIZ);
  o.set_half(job.half);
  for (const auto& l : job.layers) o.add_layers(l);
  return o;
}

std::string jobFingerprint(const BatchJob& job) {
  json items = json::array();
  for (const BatchItem& it : job.items) {
    json v = json::array();
    auto add = [&](const float* p, int n) {
      for (int i = 0; i < n; ++i) v.push_back(p[i]);
    };
    add(it.pose45.data(), 45);
    add(it.root.data(), 3);
    add(it.transl.data(), 3);
    add(it.t.data(), 3);
    add(it.K.data(), 9);
    add(it.R.data(), 9);
    if (it.box) {
      add(it.box->first.data(), 3);
      add(it.box->second.data(), 3);
    }
    items.push_back({v, it.camera, it.width, it.height, int(it.side), int(it.translOrigin)});
  }
  // the avatar by its name (a local job's path depends on where the job file was given from; a
  // served name, a shipped name and NAME.avatar.safetensors are one avatar)
  const std::string file = std::filesystem::path(job.avatarGiven).filename().string();
  const std::string name = avatarNameFromPath(file);
  const json f = {{"avatar", name.empty() ? file : name},
                  {"items", items},
                  {"appearances", job.appearances},
                  {"sampling", job.sampling},
                  {"precision", job.precision},
                  {"samples", job.samples},
                  {"size", job.size},
                  {"framing", job.framing},
                  {"seed", job.seed},
                  {"encoding", job.encoding},
                  {"layers", job.layers},
                  {"half", job.half},
                  {"png_preview", job.pngPreview}};
  return f.dump();
}

}  // namespace hvr::client
