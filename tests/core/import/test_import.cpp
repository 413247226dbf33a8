// hvr import: PyTorch zip checkpoints, pairof.ckpt, lbs_weights.pth, MANO pickles and hostile
// files, against fixtures written at test time by tests/fixtures/make_import_fixtures.py (random
// data only).
#include <gtest/gtest.h>

#include <cstring>
#include <fstream>

#include "core/avatar/avatar.h"
#include "core/base/error.h"
#include "core/formats/npy.h"
#include "core/formats/safetensors.h"
#include "core/formats/torch_checkpoint.h"
#include "core/image/image_io.h"
#include "core/import/mano_import.h"
#include "core/import/official_import.h"
#include "core/render/frame_state.h"
#include "core/render/neural_render.h"

using namespace hvr;

namespace {
std::string dir() {
  if (const char* e = std::getenv("HVR_IMPORT_FIXTURE_DIR")) return e;
  return std::string(HVR_BINARY_DIR) + "/fixtures/import";
}
const TensorFile& expected() {
  static TensorFile f = readNpz(dir() + "/expect.npz");
  return f;
}
void expectSameBytes(const Tensor& got, const Tensor& want, const std::string& what) {
  EXPECT_EQ(got.shape, want.shape) << what;
  EXPECT_EQ(got.data, want.data) << what << " differs from the source bytes";
}
void expectError(const std::function<void()>& f, const std::string& needle) {
  try {
    f();
    ADD_FAILURE() << "expected an error containing '" << needle << "'";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
  }
}
}  // namespace

TEST(TorchCheckpoint, EveryDtypeBitForBitCpuAndCuda) {
  for (const char* file : {"cpu.pt", "cuda.pt"}) {
    PyRef root = loadTorchCheckpoint(dir() + "/" + file);
    ASSERT_EQ(root->kind, PyObj::Dict);
    EXPECT_EQ(root->get("iter")->i, 123);
    TensorFile f = stateDictToTensorFile(root->get("network"), file);
    for (const char* k :
         {"f32", "f64", "f16", "bf16", "i64", "i32", "i16", "i8", "u8", "b", "scalar", "empty"}) {
      ASSERT_TRUE(f.has(k)) << file << " " << k;
      const Tensor& want = expected().get(std::string("cpu__") + k);
      expectSameBytes(f.tensors.at(k), want, std::string(file) + ":" + k);
    }
    EXPECT_EQ(f.tensors.at("bf16").dtype, DType::BF16);
    EXPECT_EQ(f.tensors.at("b").dtype, DType::BOOL);
  }
}

TEST(TorchCheckpoint, Float16ViewsWithStridesAndOffsets) {
  PyRef root = loadTorchCheckpoint(dir() + "/views.pt");
  TensorFile f = stateDictToTensorFile(root, "views.pt");
  for (const char* k : {"base", "t", "strided", "offset", "row"}) {
    EXPECT_EQ(f.tensors.at(k).dtype, DType::F16);
    expectSameBytes(f.tensors.at(k), expected().get(std::string("views__") + k), k);
  }
}

TEST(TorchCheckpoint, PairofAndLbsWeights) {
  TensorFile p = importPairofCheckpoint(dir() + "/pairof.ckpt");
  EXPECT_TRUE(p.has("part_encoder.fc_pos.weight"));
  EXPECT_FALSE(p.has("model.decoder.lin0.weight"));
  expectSameBytes(p.tensors.at("decoder.lin2.weight"),
                  expected().get("pairof__decoder.lin2.weight"), "pairof decoder");
  HandModel base =
      HandModel::load(std::string(HVR_SOURCE_DIR) + "/assets/hands/webxr_right.hand.safetensors");
  HandModel hd = importLbsWeights(dir() + "/lbs_weights.pth", base);
  EXPECT_EQ(hd.numVertices(), 18514);
  auto w = expected().get("lbs__weights").toFloat();
  EXPECT_EQ(0, std::memcmp(hd.weights.data(), w.data(), w.size() * 4)) << "weights bit for bit";
  expectError(
      [&] {
        importLbsWeights(dir() + "/lbs_weights.pth",
                         HandModel::load(std::string(HVR_SOURCE_DIR) +
                                         "/assets/hands/webxr_right.hand.safetensors"),
                         1);
      },
      "expected (4630, 16)");
}

TEST(TorchCheckpoint, HostileFilesAreClearErrors) {
  const std::string d = dir() + "/";
  expectError([&] { loadTorchCheckpoint(d + "legacy.pt"); }, "legacy (pre-1.6");
  expectError([&] { loadTorchCheckpoint(d + "truncated.pt"); }, "truncated");
  expectError([&] { loadTorchCheckpoint(d + "corrupt_method.pt"); }, "compression method 99");
  expectError([&] { loadTorchCheckpoint(d + "huge_member.pt"); },
              "has size 4294967280 but 2 stored bytes");
  EXPECT_THROW(loadTorchCheckpoint(d + "scribbled.pt"), Error);
  expectError([&] { loadTorchCheckpoint(d + "os_system.pt"); },
              "global 'os.system', which is not on the allow-list");
  expectError([&] { loadTorchCheckpoint(d + "deep.pt"); }, "nests deeper than");
  expectError([&] { loadTorchCheckpoint(d + "nested.pt"); }, "STOP with 100000 values");
  expectError([&] { loadTorchCheckpoint(d + "short_storage.pt"); },
              "reads element 7 of storage '0' which has 4");
  expectError([&] { loadTorchCheckpoint(d + "storage_too_small.pt"); },
              "storage '0' has 8 bytes, shorter than its 4 elements");
  // Every prefix of a valid checkpoint is an error, never a crash.
  auto good = readFileBytes(d + "cpu.pt");
  for (size_t cut = 0; cut < good.size(); cut += good.size() / 97 + 1)
    EXPECT_THROW(loadTorchCheckpointBytes(
                     std::vector<uint8_t>(good.begin(), good.begin() + long(cut)), "cut"),
                 Error);
}

TEST(OfficialImport, AvatarRendersBitIdenticalToTheDirectFile) {
  const std::string fx = std::string(HVR_BINARY_DIR) + "/fixtures/avatar";
  TensorFile imported = importOfficialAvatar(fx + "/latest.tar", {{"name", "synthetic-fixture"}});
  auto bytes = serializeSafetensors(imported);
  Avatar a = Avatar::fromTensorFile(parseSafetensors(bytes.data(), bytes.size()), "imported");
  Avatar b = Avatar::load(fx + "/avatar.safetensors");
  FrameInput in;
  in.seed = 9;
  in.root = Vec3f(0.1f, 1.5f, 0.1f);
  std::vector<uint8_t> exr[2];
  for (int i = 0; i < 2; ++i) {
    const Avatar& av = i ? b : a;
    FrameState fs = buildFrame(av, in);
    NeuralRenderParams p;
    autoFrame(fs, 24, 5.f, &p.cam, &p.Th);
    exr[i] = encodeExr(renderNeural(av, fs, p).image, ExrCompression::Zip);
  }
  EXPECT_EQ(exr[0], exr[1]);
  // Wrong shapes and missing keys name the key, the expected and the actual shape.
  TensorFile broken = imported;
  broken.tensors.erase("shadow_network.lin3.weight");
  expectError([&] { Avatar::fromTensorFile(broken, "avatar"); },
              "missing tensor 'shadow_network.lin3.weight'");
  broken = imported;
  std::vector<float> z(static_cast<size_t>(64 * 60), 0.f);
  broken.tensors["smpl_body.coap.decoder.lin1.weight"] = Tensor::fromFloat({64, 60}, z.data());
  expectError([&] { Avatar::fromTensorFile(broken, "avatar"); },
              "tensor 'smpl_body.coap.decoder.lin1.weight' has shape (64, 60), expected (-1, 128)");
  expectError(
      [&] {
        importOfficialAvatar(fx + "/latest.tar", {{"bogus", "1"}});
      },
      "'bogus' is not an avatar setting");
  expectError(
      [&] {
        importOfficialAvatar(fx + "/latest.tar", {{"sigma", "abc"}});
      },
      "metadata 'sigma' is 'abc'");
}

TEST(ManoImport, SyntheticPickleRightAndLeft) {
  HandModel r = importManoPickle(dir() + "/MANO_RIGHT.pkl");
  const TensorFile& e = expected();
  auto cmp = [&](const float* got, const char* key) {
    auto want =
        e.get(std::string("mano__") + key).toFloat();  // float64 -> float32, as hvr stores it
    EXPECT_EQ(0, std::memcmp(got, want.data(), want.size() * 4)) << key;
  };
  EXPECT_EQ(r.numVertices(), 778);
  EXPECT_EQ(r.faces.rows(), 1538);
  EXPECT_EQ(r.seal_loop.size(), 16u);
  EXPECT_EQ(r.side, Side::Right);
  cmp(r.v_template.data(), "v_template");
  cmp(r.weights.data(), "weights");
  cmp(r.posedirs.data(), "posedirs");        // Fortran-ordered in the pickle
  cmp(r.J_regressor.data(), "J_regressor");  // CSC -> dense
  cmp(r.shapedirs.data(), "shapedirs");      // chumpy Select over a Ch
  cmp(r.hands_mean.data(), "hands_mean");
  cmp(r.hands_components.data(), "hands_components");
  auto f = e.get("mano__f").toInt64();
  for (size_t i = 0; i < f.size(); ++i) ASSERT_EQ(r.faces.data()[i], f[i]);
  EXPECT_EQ(r.parents[0], -1);
  EXPECT_EQ(r.parents[15], 14);
  HandModel l = importManoPickle(dir() + "/MANO_LEFT.pkl");
  EXPECT_EQ(l.side, Side::Left);
  for (Eigen::Index v = 0; v < 778; v += 50) {
    EXPECT_EQ(l.shapedirs(3 * v, 2), -r.shapedirs(3 * v, 2)) << "left: x of shapedirs negated";
    EXPECT_EQ(l.shapedirs(3 * v + 1, 2), r.shapedirs(3 * v + 1, 2));
  }
  // A pickle that calls os.system is refused by the same reader.
  std::string evil =
      "\x80\x02"
      "cos\nsystem\nq\x00X\x04\x00\x00\x00trueq\x01\x85q\x02Rq\x03.";
  std::vector<uint8_t> ev(evil.begin(), evil.end());
  expectError([&] { importManoPickleBytes(ev, "evil.pkl", false, {}); }, "'os.system'");
}
