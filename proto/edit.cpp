#include "proto/edit.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <sstream>

#include "core/base/error.h"

namespace hvr::api {

namespace pb = hvr::v1;

std::string fmtRange(const char* field, double v, double lo, double hi) {
  std::ostringstream os;
  os << field << " is " << v << ", allowed " << lo << " .. " << hi;
  return os.str();
}

std::string echo(std::string_view s, size_t maxChars) {
  std::string o;
  o.reserve(std::min(s.size(), maxChars) + 2);
  o.push_back('"');
  static const char* hex = "0123456789abcdef";
  size_t i = 0;
  for (; i < s.size() && i < maxChars; ++i) {
    const unsigned char c = static_cast<unsigned char>(s[i]);
    if (c == '"' || c == '\\') {
      o.push_back('\\');
      o.push_back(char(c));
    } else if (c < 0x20 ||
               c >= 0x7f) {  // control bytes and non-ASCII: no forged lines, no terminal escapes
      o += "\\x";
      o.push_back(hex[c >> 4]);
      o.push_back(hex[c & 15]);
    } else {
      o.push_back(char(c));
    }
  }
  o.push_back('"');
  if (i < s.size()) o += "... (" + std::to_string(s.size()) + " bytes)";
  return o;
}

bool finiteAll(const google::protobuf::RepeatedField<float>& r) {
  for (float v : r)
    if (!std::isfinite(v)) return false;
  return true;
}

std::string validateEdit(const pb::Edit& e, const std::string& f) {
  if (!std::isfinite(e.light_scale()) || e.light_scale() < 0 || e.light_scale() > 100)
    return fmtRange((f + ".light_scale").c_str(), e.light_scale(), 0, 100);
  if (e.albedo_shift_size() != 0 && e.albedo_shift_size() != 3)
    return f + ".albedo_shift has " + std::to_string(e.albedo_shift_size()) +
           " values, expected 3 (or none)";
  if (e.albedo_target_mean_size() != 0 && e.albedo_target_mean_size() != 3)
    return f + ".albedo_target_mean has " + std::to_string(e.albedo_target_mean_size()) +
           " values, expected 3 (or none)";
  if (e.albedo_shift_size() && e.albedo_target_mean_size())
    return f + ": give albedo_shift or albedo_target_mean, not both";
  if (!finiteAll(e.albedo_shift()) || !finiteAll(e.albedo_target_mean()))
    return f + ": albedo values must be finite";
  if (e.shadow_bones_size() > 16)
    return f + ".shadow_bones has " + std::to_string(e.shadow_bones_size()) +
           " entries, allowed at most 16 (bones 0 .. 15, each once)";
  uint32_t seen = 0;
  for (uint32_t b : e.shadow_bones()) {
    if (b > 15) return f + ".shadow_bones has " + std::to_string(b) + ", allowed 0 .. 15";
    if (seen & (1u << b))
      return f + ".shadow_bones has bone " + std::to_string(b) +
             " twice, expected each bone at most once";
    seen |= 1u << b;
  }
  return "";
}

RenderEdit toRenderEdit(const pb::Edit& e) {
  RenderEdit r;
  r.lightScale = e.light_scale() == 0 ? 1.f : e.light_scale();
  if (e.albedo_shift_size() == 3)
    r.albedoShift = Vec3f(e.albedo_shift(0), e.albedo_shift(1), e.albedo_shift(2));
  if (e.albedo_target_mean_size() == 3)
    r.albedoTargetMean =
        Vec3f(e.albedo_target_mean(0), e.albedo_target_mean(1), e.albedo_target_mean(2));
  r.albedoClamp = e.albedo_clamp();
  for (uint32_t b : e.shadow_bones()) r.shadowMask = uint16_t(r.shadowMask | (1u << b));
  return r;
}

std::string pngLayersError(const std::vector<std::string>& layers) {
  if (layers.size() > 1)
    return "has " + std::to_string(layers.size()) +
           " layers; a PNG shows one (rgba, albedo, illum, depth or normal)";
  if (layers.size() == 1 && layers[0] == "occupancy")
    return "is occupancy, which has 16 channels; a PNG shows rgba, albedo, illum, depth or normal";
  return "";
}

Image pngView(const Image& src, const std::string& layer) {
  if (layer.empty() || layer == "rgba") return src;
  const Channel* a = src.find("A");
  if (!a) fail("PNG ", layer, ": the frame has no A channel");
  auto need = [&](const char* name) {
    const Channel* c = src.find(name);
    if (!c) fail("PNG ", layer, ": the frame has no ", name, " channel");
    return c;
  };
  Image v;
  v.width = src.width;
  v.height = src.height;
  const size_t n = size_t(src.width) * size_t(src.height);
  auto add = [&](const char* name, std::vector<float> data) {
    Channel c;
    c.name = name;
    c.data = std::move(data);
    v.channels.push_back(std::move(c));
  };
  std::vector<float> r(n), g(n), b(n);
  if (layer == "albedo" || layer == "normal") {
    const bool nrm = layer == "normal";
    const Channel *x = need(nrm ? "N.X" : "albedo.R"), *y = need(nrm ? "N.Y" : "albedo.G"),
                  *z = need(nrm ? "N.Z" : "albedo.B");
    for (size_t i = 0; i < n; ++i) {
      r[i] = nrm ? 0.5f * (x->data[i] + 1)
                 : x->data[i];  // normals: (n + 1) / 2, the usual normal-map colours
      g[i] = nrm ? 0.5f * (y->data[i] + 1) : y->data[i];
      b[i] = nrm ? 0.5f * (z->data[i] + 1) : z->data[i];
    }
  } else if (layer == "illum") {
    const Channel* y = need("illum.Y");
    for (size_t i = 0; i < n; ++i) r[i] = g[i] = b[i] = y->data[i];
  } else if (layer == "depth") {
    // Near bright, far dark over the foreground's own depth range (1 .. 0.15); background
    // transparent.
    const Channel* z = need("Z");
    float lo = std::numeric_limits<float>::infinity(), hi = -lo;
    for (size_t i = 0; i < n; ++i)
      if (a->data[i] > 0 && std::isfinite(z->data[i]))
        lo = std::min(lo, z->data[i]), hi = std::max(hi, z->data[i]);
    for (size_t i = 0; i < n; ++i) {
      const float t = hi > lo ? (z->data[i] - lo) / (hi - lo) : 0.f;
      r[i] = g[i] = b[i] = std::isfinite(z->data[i]) ? 1.f - 0.85f * std::clamp(t, 0.f, 1.f) : 0.f;
    }
  } else {
    fail("PNG: layer ", layer, " has no 8-bit view (rgba, albedo, illum, depth, normal)");
  }
  add("R", std::move(r));
  add("G", std::move(g));
  add("B", std::move(b));
  add("A", a->data);
  // Albedo is a colour (sRGB-encoded like rgba when the frame is linear); illum, depth and normal
  // views are data, shown as they are.
  if (layer == "albedo" && isLinearColour(src)) {
    v.attributes["colour"] = src.attributes.at("colour");
    if (src.attributes.count("alpha")) v.attributes["alpha"] = src.attributes.at("alpha");
  }
  return v;
}

std::vector<uint8_t> encodeOutput(const Image& src, const hvr::v1::Output& out,
                                  std::vector<std::string>* channels) {
  if (out.encoding() == hvr::v1::ENCODING_PNG) {
    channels->assign({"R", "G", "B", "A"});
    return encodePng(pngView(src, out.layers_size() ? out.layers(0) : std::string()));  // in memory
  }
  Image img;
  img.width = src.width;
  img.height = src.height;
  img.attributes = src.attributes;
  img.hasCamera = src.hasCamera;
  img.worldToCamera = src.worldToCamera;
  img.worldToNDC = src.worldToNDC;
  auto wanted = [&](const std::string& name) {
    if (out.layers_size() == 0) return true;
    for (const std::string& l : out.layers()) {
      if (l == "rgba" && (name == "R" || name == "G" || name == "B" || name == "A")) return true;
      if (l == "albedo" && name.rfind("albedo.", 0) == 0) return true;
      if (l == "illum" && name.rfind("illum.", 0) == 0) return true;
      if (l == "depth" && name == "Z") return true;
      if (l == "normal" && name.rfind("N.", 0) == 0) return true;
      if (l == "occupancy" && name.rfind("occ.", 0) == 0) return true;
    }
    return false;
  };
  for (const Channel& c : src.channels)
    if (wanted(c.name)) {
      img.channels.push_back(c);
      if (out.half() && img.channels.back().type == PixelType::Float && c.name != "Z")
        img.channels.back().type = PixelType::Half;
      channels->push_back(c.name);
    }
  ExrCompression c = ExrCompression::Piz;
  if (out.encoding() == hvr::v1::ENCODING_EXR_ZIP) c = ExrCompression::Zip;
  if (out.encoding() == hvr::v1::ENCODING_EXR_NONE) c = ExrCompression::None;
  if (out.encoding() == hvr::v1::ENCODING_EXR_DWAA) c = ExrCompression::Dwaa;
  return encodeExr(img, c);
}

}  // namespace hvr::api
