// The training-data commands (hvr inside, synth, prepare, masks): thin glue from flags to
// core/data. Why one file of ~530 lines: the four commands share the flag parsing, the atomic image
// writes and the progress reporting; each command's run is a section.
#include "client/train_data.h"

#include <unistd.h>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <sstream>
#include <tuple>

#include "client/commands.h"
#include "client/progress.h"
#include "client/remote.h"
#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/data/interhand.h"
#include "core/data/synth.h"
#include "core/formats/safetensors.h"
#include "core/image/image_io.h"
#include "core/render/frame_state.h"
#include "core/render/mesh_render.h"
#include "core/render/neural_render.h"

namespace hvr::client {

namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

std::vector<std::string> splitList(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ','))
    if (!item.empty()) out.push_back(item);
  if (out.empty()) fail("--splits is empty");
  return out;
}

std::vector<InterHandFrame> framesOf(const std::string& root, const std::string& split,
                                     const HandModel& base, int size, int every,
                                     const std::string& hands = "right") {
  InterHandOptions o;
  o.annotations = root + "/annotations/" + split;
  o.split = split;
  o.size = size;
  o.every = every;
  o.keepHands(hands);
  auto frames = loadInterHand(o, base);
  if (frames.empty())
    fail(o.annotations, ": no ", hands == "both" ? "" : hands + "-hand ",
         "frames with MANO parameters");
  return frames;
}

// The reference's mask rule (section 10.3): silhouette pixels (alpha >= 0.5) whose channel-mean
// intensity lies in (10, 200); of those, the largest 8-connected region, its holes filled (what
// filling the largest external contour gives).
std::vector<uint8_t> handMask(const std::vector<float>& alpha, const Image8& img) {
  const int W = img.width, H = img.height;
  const size_t N = size_t(W) * size_t(H);
  std::vector<uint8_t> m(N, 0);
  for (int y = 0; y < H; ++y)
    for (int x = 0; x < W; ++x) {
      const size_t k = size_t(y) * size_t(W) + size_t(x);
      const float mean =
          (float(img.at(x, y, 0)) + float(img.at(x, y, 1)) + float(img.at(x, y, 2))) / 3.f;
      m[k] = alpha[k] >= 0.5f && mean > 10.f && mean < 200.f;
    }
  // Connected regions (8-neighbourhood) of m, by flood fill; `of` = which value, `conn8` = diagonal
  // steps.
  auto regions = [&](uint8_t of, bool conn8, std::vector<int>* label) {
    label->assign(N, -1);
    std::vector<size_t> sizes, stack;
    for (size_t s = 0; s < N; ++s) {
      if (m[s] != of || (*label)[s] >= 0) continue;
      const int id = int(sizes.size());
      size_t count = 0;
      stack.assign(1, s);
      (*label)[s] = id;
      while (!stack.empty()) {
        const size_t k = stack.back();
        stack.pop_back();
        ++count;
        const int x = int(k % size_t(W)), y = int(k / size_t(W));
        for (int dy = -1; dy <= 1; ++dy)
          for (int dx = -1; dx <= 1; ++dx) {
            if ((dx == 0 && dy == 0) || (!conn8 && dx != 0 && dy != 0)) continue;
            const int u = x + dx, v = y + dy;
            if (u < 0 || v < 0 || u >= W || v >= H) continue;
            const size_t q = size_t(v) * size_t(W) + size_t(u);
            if (m[q] == of && (*label)[q] < 0) {
              (*label)[q] = id;
              stack.push_back(q);
            }
          }
      }
      sizes.push_back(count);
    }
    return sizes;
  };
  std::vector<int> fg;
  const std::vector<size_t> sizes = regions(1, true, &fg);
  if (sizes.empty()) return m;
  const int best = int(std::max_element(sizes.begin(), sizes.end()) - sizes.begin());
  for (size_t k = 0; k < N; ++k) m[k] = fg[k] == best;
  // Holes: background regions (4-connected) that do not touch the border.
  std::vector<int> bg;
  const std::vector<size_t> bgSizes = regions(0, false, &bg);
  std::vector<bool> border(bgSizes.size(), false);
  for (int x = 0; x < W; ++x)
    for (int y : {0, H - 1})
      if (bg[size_t(y) * size_t(W) + size_t(x)] >= 0)
        border[size_t(bg[size_t(y) * size_t(W) + size_t(x)])] = true;
  for (int y = 0; y < H; ++y)
    for (int x : {0, W - 1})
      if (bg[size_t(y) * size_t(W) + size_t(x)] >= 0)
        border[size_t(bg[size_t(y) * size_t(W) + size_t(x)])] = true;
  for (size_t k = 0; k < N; ++k)
    if (bg[k] >= 0 && !border[size_t(bg[k])]) m[k] = 1;
  return m;
}

// writeImage8 through a temporary file beside the target, renamed over it (a killed run leaves no
// torn mask).
void writeImage8Atomic(const std::string& path, int W, int H, int channels, const uint8_t* px) {
  const fs::path p(path);
  const std::string tmp = (p.parent_path() / (".tmp-" + p.stem().string() + "-" +
                                              std::to_string(::getpid()) + p.extension().string()))
                              .string();
  writeImage8(tmp, W, H, channels, px);
  fs::rename(tmp, path);
}

void ensureDir(const std::string& file) {
  const fs::path p = fs::path(file).parent_path();
  if (!p.empty()) fs::create_directories(p);
}

// Box-filters a layer of the supersampled image into 8-bit RGB (grey layers repeat).
std::vector<uint8_t> downsample(const Image& img, const std::array<const char*, 3>& names, int ss) {
  const int W = img.width / ss, H = img.height / ss;
  std::vector<uint8_t> out(size_t(W) * size_t(H) * 3);
  for (int c = 0; c < 3; ++c) {
    const Channel* ch = img.find(names[size_t(c)]);
    if (!ch) fail("synth: missing layer ", names[size_t(c)]);
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x) {
        float acc = 0;
        for (int dy = 0; dy < ss; ++dy)
          for (int dx = 0; dx < ss; ++dx)
            acc += ch->data[size_t(y * ss + dy) * size_t(img.width) + size_t(x * ss + dx)];
        out[(size_t(y) * size_t(W) + size_t(x)) * 3 + size_t(c)] =
            uint8_t(std::lround(std::clamp(acc / float(ss * ss), 0.f, 1.f) * 255.f));
      }
  }
  return out;
}

}  // namespace

void TrainDataCommands::add(CLI::App& app) {
  synth_ = app.add_subcommand("synth",
                              "render ground truth (image, mask, albedo, shading) for "
                              "InterHand-layout annotations of a hand model");
  synth_
      ->add_option("root", root_,
                   "dataset root (annotations/<split>/InterHand2.6M_<split>_*.json; see "
                   "tools/hvrtools/make_synthetic.py)")
      ->required();
  synth_
      ->add_option("--hand", hand_, "MANO-HD hand model rendered (*.hand.safetensors, from hvr hd)")
      ->required();
  synth_
      ->add_option("--base", base_,
                   "the base hand the annotations refer to (hands_mean, Th, ray box)")
      ->required();
  synth_->add_option("--splits", splits_, "comma-separated splits");
  synth_->add_option("--supersample", supersample_, "samples per pixel side (box filter)")
      ->check(CLI::Range(1, 4));
  synth_
      ->add_option(
          "--key-light", keyWeight_,
          "share of the direct light from the key light (cast shadows; docs/training.md); 0 = a "
          "light at the camera alone")
      ->check(CLI::Range(0.0, 1.0));
  synth_
      ->add_option(
          "--key-frame", keyFrame_,
          "where the key light is fixed: camera (up and left of the view; the default avatar's "
          "video) or wrist (turns with the hand)")
      ->check(CLI::IsMember({"wrist", "camera"}));
  synth_->add_option(
      "--key-direction", keyDirection_,
      "X,Y,Z: towards the key light; with --key-frame camera in camera axes (x right, y down, z "
      "forward; default -0.5,-0.6,-1), with wrist the mix of the rest hand's palm normal, the "
      "direction across the palm towards the thumb and the one along it (default 0.35,0.6,0.75)");
  masks_ = app.add_subcommand("masks",
                              "hand masks (masks_removeblack/) of an InterHand-layout capture from "
                              "its MANO fits, as the reference makes them");
  masks_
      ->add_option("root", root_,
                   "dataset root (annotations/<split>/..., images/<split>/<file_name>)")
      ->required();
  masks_
      ->add_option(
          "--base", base_,
          "your MANO_RIGHT imported with hvr import mano (left hands are its mirror image)")
      ->required();
  masks_->add_option("--splits", splits_, "comma-separated splits");
  masks_->add_option("--hands", hands_, "annotations' hand_type: right, left or both")
      ->check(CLI::IsMember({"right", "left", "both"}));
  inside_ = app.add_subcommand(
      "inside", "label points inside/outside closed meshes (PairOF pre-training ground truth)");
  inside_
      ->add_option("input", root_,
                   "safetensors: faces (F,3) int32 and, per item i, v_<i> (V,3) and p_<i> (N,3)")
      ->required();
  inside_->add_option("-o,--out", out_, "safetensors with inside_<i> (N) uint8")->required();
  prepare_ = app.add_subcommand("prepare",
                                "crop an InterHand-layout dataset and record an avatar's shaded "
                                "samples (fixed geometry) for the trainer");
  prepare_
      ->add_option("root", root_,
                   "dataset root (InterHand layout: annotations/, images/, masks_removeblack/)")
      ->required();
  prepare_->add_option("--avatar", avatar_, "avatar whose geometry (M_shape, PairOF) is used")
      ->required();
  prepare_
      ->add_option("--base", base_,
                   "the base (non-HD) hand model of the annotations: hands_mean, Th, ray box")
      ->required();
  prepare_->add_option("-o,--out", out_, "cache folder (<split>/frame_<n>.safetensors)")
      ->required();
  prepare_->add_option("--splits", splits_, "comma-separated splits");
  prepare_->add_option("--size", size_, "crop size")->check(CLI::Range(16, 1024));
  prepare_->add_option("--every", every_, "keep every n-th frame")->check(CLI::Range(1, 1000000));
  prepare_
      ->add_option("--hands", hands_,
                   "annotations' hand_type to use: right, left or both; a hand of the other side "
                   "than the avatar's "
                   "is mirrored into it (crops flipped, pose and camera mirrored)")
      ->check(CLI::IsMember({"right", "left", "both"}));
  prepare_
      ->add_option("--shade-threshold", shadeThreshold_,
                   "record samples whose compositing weight exceeds this")
      ->check(CLI::Range(0.0, 0.1));
}

bool TrainDataCommands::run(int* rc) {
  if (inside_ && *inside_) {
    const TensorFile in = readSafetensors(root_);
    const Tensor& ft = in.get("faces", {-1, 3}, root_);
    MatX3i F(ft.shape[0], 3);
    {
      auto fi = ft.toInt64();
      for (size_t k = 0; k < fi.size(); ++k) F.data()[k] = int(fi[k]);
    }
    TensorFile out;
    size_t total = 0;
    for (int i = 0;; ++i) {
      const std::string vk = "v_" + std::to_string(i), pk = "p_" + std::to_string(i);
      if (!in.has(vk)) break;
      const Tensor& vt = in.get(vk, {-1, 3}, root_);
      auto vv = vt.toFloat();
      const MatX3f V = Eigen::Map<MatX3f>(vv.data(), vt.shape[0], 3);
      if (F.minCoeff() < 0 || F.maxCoeff() >= V.rows())
        fail(root_, ": faces index ", F.maxCoeff(), " outside the ", V.rows(), " vertices of '", vk,
             "'");
      const Tensor& pt = in.get(pk, {-1, 3}, root_);
      auto pv = pt.toFloat();
      const auto lab = insideMesh(V, F, pv.data(), size_t(pt.shape[0]));
      Tensor t;
      t.dtype = DType::U8;
      t.shape = {pt.shape[0]};
      t.data = lab;
      out.tensors["inside_" + std::to_string(i)] = t;
      total += lab.size();
    }
    if (out.tensors.empty()) fail(root_, ": no items (expected v_0, p_0, ...)");
    writeSafetensors(out_, out);
    std::printf("hvr inside: %zu meshes, %zu points -> %s\n", out.tensors.size(), total,
                out_.c_str());
    *rc = 0;
    return true;
  }
  if (masks_ && *masks_) {
    // Section 10.3 of the reference: the posed original MANO (betas, pose, Th) filled in the full
    // camera, pixels whose mean intensity lies in (10, 200), the largest region with its holes
    // filled; a 3-channel 0/255 image at masks_removeblack/<split>/<file_name>, written atomically.
    const HandModel base = HandModel::load(base_);
    if (base.side != Side::Right)
      fail("--base is a ", sideName(base.side),
           " hand; give the right MANO (left hands are rendered as its mirror image)");
    std::vector<uint8_t> bones = argmaxBones(base.weights);
    for (const std::string& split : splitList(splits_)) {
      InterHandOptions o;
      o.annotations = root_ + "/annotations/" + split;
      o.split = split;
      o.keepHands(hands_);
      o.keepMesh = true;
      const auto frames = loadInterHand(o, base);
      if (frames.empty())
        fail(o.annotations, ": no ", hands_ == "both" ? "" : hands_ + "-hand ",
             "frames with MANO parameters");
      Progress bar("hvr masks " + split + ": frames", frames.size());
      size_t empty = 0;
      for (size_t i = 0; i < frames.size(); ++i) {
        const InterHandFrame& f = frames[i];
        const Image8 img = readImage8(root_ + "/images/" + split + "/" + f.fileName);
        if (img.width != f.imageWidth || img.height != f.imageHeight)
          fail(root_, "/images/", split, "/", f.fileName, ": ", img.width, "x", img.height,
               " pixels, but data.json says ", f.imageWidth, "x", f.imageHeight);
        const Camera cam = f.imageCamera();
        MeshRenderOptions ro;
        ro.aoSamples = 0;
        bones.resize(size_t(f.mesh.rows()), 0);
        const Image sil = renderMesh(f.mesh, f.meshFaces, bones, cam, ro);
        const std::vector<uint8_t> m = handMask(sil.find("A")->data, img);
        std::vector<uint8_t> px(m.size() * 3);
        size_t n = 0;
        for (size_t k = 0; k < m.size(); ++k) {
          px[3 * k] = px[3 * k + 1] = px[3 * k + 2] = m[k] ? 255 : 0;
          n += m[k];
        }
        empty += n == 0;
        const std::string path = root_ + "/masks_removeblack/" + split + "/" + f.fileName;
        ensureDir(path);
        writeImage8Atomic(path, img.width, img.height, 3, px.data());
        bar.update(i + 1);
      }
      bar.finish();
      std::printf("hvr masks: %s: %zu masks -> %s/masks_removeblack/%s%s\n", split.c_str(),
                  frames.size(), root_.c_str(), split.c_str(),
                  empty ? (" (" + std::to_string(empty) +
                           " empty: the hand's pixels are outside (10, 200) or off the image)")
                              .c_str()
                        : "");
    }
    *rc = 0;
    return true;
  }
  if (synth_ && *synth_) {
    const HandModel hd = HandModel::load(hand_), base = HandModel::load(base_);
    const MatX3f albedo = proceduralAlbedo(hd);
    for (const std::string& split : splitList(splits_)) {
      auto frames = framesOf(root_, split, base, 256, 1);
      Progress bar("hvr synth " + split + ": frames", frames.size());
      for (size_t i = 0; i < frames.size(); ++i) {
        InterHandFrame f = frames[i];
        const int ss = supersample_;
        f.imageK(0, 0) *= float(ss);
        f.imageK(1, 1) *= float(ss);
        f.imageK(0, 2) = f.imageK(0, 2) * float(ss) + 0.5f * float(ss - 1);
        f.imageK(1, 2) = f.imageK(1, 2) * float(ss) + 0.5f * float(ss - 1);
        f.imageWidth *= ss;
        f.imageHeight *= ss;
        SynthOptions so;
        so.keyWeight = keyWeight_;
        so.keyInCamera = keyFrame_ == "camera";
        if (!keyDirection_.empty()) {
          const std::vector<float> d = parseFloatList(keyDirection_, "--key-direction", 3);
          if (!(Vec3f(d[0], d[1], d[2]).norm() > 0.f))
            fail("--key-direction: expected a non-zero direction, got ", keyDirection_);
          if (so.keyInCamera)
            so.keyCamera = Vec3f(d[0], d[1], d[2]);
          else
            std::tie(so.keyPalm, so.keyThumbward, so.keyAlong) = std::tie(d[0], d[1], d[2]);
        }
        const Image img = renderSynthFrame(hd, albedo, f, so);
        const int W = frames[i].imageWidth, H = frames[i].imageHeight;
        auto rgb = downsample(img, {"R", "G", "B"}, ss),
             alb = downsample(img, {"albedo.R", "albedo.G", "albedo.B"}, ss),
             shd = downsample(img, {"shading.Y", "shading.Y", "shading.Y"}, ss),
             cov = downsample(img, {"A", "A", "A"}, ss),
             lit = img.find("shading_lit.Y")
                       ? downsample(img, {"shading_lit.Y", "shading_lit.Y", "shading_lit.Y"}, ss)
                       : shd,
             shadow = img.find("shadow.Y")
                          ? downsample(img, {"shadow.Y", "shadow.Y", "shadow.Y"}, ss)
                          : std::vector<uint8_t>(shd.size(), 0);
        for (auto& v : cov) v = v >= 128 ? 255 : 0;
        for (auto& v : shadow)
          v = v >= 128 ? 255 : 0;  // pixels at least half in the key light's cast shadow
        // Palm pixels (hit bone 0), for measuring edits on the palm, and every pixel's bone (the
        // most frequent of its sub-pixels' hit bones, 255 = background) for edits of other bones.
        std::vector<uint8_t> palm(size_t(W) * size_t(H) * 3, 0),
            boneMap(size_t(W) * size_t(H) * 3, 255);
        if (const Channel* b = img.find("bone"))
          for (int y = 0; y < H; ++y)
            for (int x = 0; x < W; ++x) {
              int count[kNumJoints + 1] = {};
              for (int dy = 0; dy < ss; ++dy)
                for (int dx = 0; dx < ss; ++dx) {
                  const uint32_t k =
                      b->idata[size_t(y * ss + dy) * size_t(img.width) + size_t(x * ss + dx)];
                  ++count[k < uint32_t(kNumJoints) ? k : kNumJoints];
                }
              const uint8_t v = 2 * count[0] >= ss * ss ? 255 : 0;
              const int best = int(std::max_element(count, count + kNumJoints + 1) - count);
              for (int c = 0; c < 3; ++c) {
                palm[(size_t(y) * size_t(W) + size_t(x)) * 3 + size_t(c)] = v;
                boneMap[(size_t(y) * size_t(W) + size_t(x)) * 3 + size_t(c)] =
                    best == kNumJoints ? 255 : uint8_t(best);
              }
            }
        // Every layer's folder, and the shading without each edit group's cast shadows
        // (SynthOptions::unshadowGroups), then one write loop.
        std::vector<std::pair<std::string, std::vector<uint8_t>>> unshadowed;
        for (const auto& g : so.unshadowGroups) {
          const std::string layer = "shading_without_" + g.name + ".Y";
          if (img.find(layer))
            unshadowed.emplace_back(
                "shading_without_" + g.name,
                downsample(img, {layer.c_str(), layer.c_str(), layer.c_str()}, ss));
        }
        std::vector<std::pair<std::string, const std::vector<uint8_t>*>> outputs = {
            {"images", &rgb}, {"masks_removeblack", &cov}, {"albedo", &alb},    {"shading", &shd},
            {"palm", &palm},  {"shading_lit", &lit},       {"shadow", &shadow}, {"bone", &boneMap}};
        for (const auto& [dir, px] : unshadowed) outputs.emplace_back(dir, &px);
        for (const auto& [dir, px] : outputs) {
          const std::string path = root_ + "/" + dir + "/" + split + "/" + f.fileName;
          ensureDir(path);
          writeImage8(path, W, H, 3, px->data());
        }
        bar.update(i + 1);
      }
    }
    *rc = 0;
    return true;
  }
  if (prepare_ && *prepare_) {
    const Avatar avatar = Avatar::load(avatar_);
    const HandModel base = HandModel::load(base_);
    for (const std::string& split : splitList(splits_)) {
      auto frames = framesOf(root_, split, base, size_, every_, hands_);
      Progress bar("hvr prepare " + split + ": frames", frames.size());
      size_t nSamples = 0;
      for (size_t i = 0; i < frames.size(); ++i) {
        const InterHandFrame& f = frames[i];
        const std::string rel = split + "/" + f.fileName;
        const Image8 rgb = readImage8(root_ + "/images/" + rel),
                     mask = readImage8(root_ + "/masks_removeblack/" + rel);
        if (rgb.width != f.imageWidth || rgb.height != f.imageHeight)
          fail(root_, "/images/", rel, ": ", rgb.width, "x", rgb.height,
               " pixels, but data.json says ", f.imageWidth, "x", f.imageHeight);
        const int S = size_;
        // The other hand than the avatar's is trained as its mirror image: the crops flipped, the
        // pose and the camera mirrored (mirrorInput / mirrorParams, exact), so the avatar sees its
        // own side.
        const HandSide hs(avatar, f.input, f.side);
        auto crop = [&](const Image8& im, int ch) {
          std::vector<float> c = cropImage(im, f, S, ch);
          if (hs.mirror) flipLeftRight(&c, S, S, ch);  // x <-> S - 1 - x, as mirrorParams maps cx
          return c;
        };
        TensorFile out;
        out.tensors["rgb"] = Tensor::fromFloat({S, S, 3}, crop(rgb, 3).data());
        std::vector<float> m = crop(mask, 1);
        for (float& v : m) v = v * 255.f > 150.f ? 1.f : 0.f;  // reference: bilinear, then > 150
        out.tensors["mask"] = Tensor::fromFloat({S, S}, m.data());
        std::vector<std::string> extras = {"albedo", "shading", "palm", "shading_lit", "shadow"};
        for (const auto& g : SynthOptions{}.unshadowGroups)
          extras.push_back("shading_without_" + g.name);
        for (const std::string& extra : extras) {
          const std::string path = root_ + "/" + extra + "/" + rel;
          if (fs::exists(path))
            out.tensors[std::string("gt_") + extra] =
                Tensor::fromFloat({S, S, 3}, crop(readImage8(path), 3).data());
        }
        // The bone map resampled by nearest neighbour (labels do not interpolate), one channel.
        if (const std::string path = root_ + "/bone/" + rel; fs::exists(path)) {
          std::vector<float> lab = cropLabels(readImage8(path), f, S, 255.f);
          if (hs.mirror) flipLeftRight(&lab, S, S, 1);
          out.tensors["gt_bone"] = Tensor::fromFloat({S, S}, lab.data());
        }
        FrameInput in = hs.stateInput();
        in.seed = uint64_t(f.imageId);
        const FrameState st = buildFrame(avatar, in);
        NeuralRenderParams p = f.params;
        hs.intoAvatarWorld(&p, st);  // (InterHand's Th: the network origin, translOrigin MiddleMcp)
        std::vector<SampleRecord> rec;
        p.samples = &rec;
        p.shadeThreshold = shadeThreshold_;
        // The reference grid with the bone-box skip and early termination: exact for every sample
        // whose weight can exceed the threshold (hvr's fast mode without the calibrated shell, in
        // f32: the trainer recomputes SELF on these records in f32 and must reproduce this render).
        p.sampling = Sampling::Fast;
        p.fastSamples = avatar.cfg.nRaySamples;
        p.useShell = false;
        p.coarseStride = 1;         // every grid sample (coarse-then-refine is an approximation)
        p.fastTermination = 1e-4f;  // rays end only when nothing visible is left, and are not
        p.fastClose = false;  //   closed (a closed ray's last weight would differ from its record)
        p.fastShadeThreshold = shadeThreshold_;
        p.precision = PrecisionRequest::F32;
        const NeuralFrame nf = renderNeural(avatar, st, p);
        const int64_t M = int64_t(rec.size());
        std::vector<int32_t> pix(rec.size()), knn(4 * rec.size());
        std::vector<float> w(rec.size()), D(16 * rec.size()), idw(4 * rec.size());
        for (size_t j = 0; j < rec.size(); ++j) {
          pix[j] = rec[j].pixel;
          w[j] = rec[j].w;
          std::copy(rec[j].D, rec[j].D + 16, &D[16 * j]);
          std::copy(rec[j].knn, rec[j].knn + 4, &knn[4 * j]);
          std::copy(rec[j].idw, rec[j].idw + 4, &idw[4 * j]);
        }
        out.tensors["pixel"] = Tensor::fromInt32({M}, pix.data());
        out.tensors["w"] = Tensor::fromFloat({M}, w.data());
        out.tensors["D"] = Tensor::fromFloat({M, 16}, D.data());
        out.tensors["knn"] = Tensor::fromInt32({M, 4}, knn.data());
        out.tensors["idw"] = Tensor::fromFloat({M, 4}, idw.data());
        out.tensors["alpha"] = Tensor::fromFloat({S, S}, nf.alpha.data());
        std::vector<float> rm(nf.rayMask.begin(), nf.rayMask.end());
        out.tensors["ray_mask"] = Tensor::fromFloat({S, S}, rm.data());
        out.tensors["full_pose"] = Tensor::fromFloat({48}, st.fullPose.data());
        out.tensors["render_rgb"] = Tensor::fromFloat({S, S, 3}, nf.rgb.data());
        out.metadata["file_name"] = f.fileName;
        out.metadata["side"] = sideName(f.side);
        if (hs.mirror) out.metadata["mirrored"] = "1";
        out.metadata["image_id"] = std::to_string(f.imageId);
        out.metadata["avatar"] = avatar_;
        char name[64];
        std::snprintf(name, sizeof name, "/frame_%05zu.safetensors", i);
        const std::string path = out_ + "/" + split + name;
        ensureDir(path);
        writeSafetensors(path, out);
        nSamples += rec.size();
        bar.update(i + 1);
      }
      std::printf("hvr prepare: %s: %zu frames, %zu shaded samples (%.1f per frame) -> %s/%s\n",
                  split.c_str(), frames.size(), nSamples, double(nSamples) / double(frames.size()),
                  out_.c_str(), split.c_str());
    }
    *rc = 0;
    return true;
  }
  return false;
}

namespace {

class TrainDataCommand final : public Command {
 public:
  void add(CLI::App& app) override { t_.add(app); }
  std::optional<int> run() override {
    int rc = 0;
    if (t_.run(&rc)) return rc;
    return std::nullopt;
  }

 private:
  TrainDataCommands t_;
};

}  // namespace

std::unique_ptr<Command> makeTrainDataCommands() { return std::make_unique<TrainDataCommand>(); }

}  // namespace hvr::client
